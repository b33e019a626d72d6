"""End to end, as a user runs it: real Prefect server, real MLflow server, a process worker,
`prefect deploy`, `prefect deployment run pretrain/offline` and `secl/loop` (smoke profile),
then assertions on the MLflow store. Uses scripts/services.sh, the same script `make demo` runs.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import uuid
from pathlib import Path

import pytest
import requests
from mlflow.tracking import MlflowClient

from sentinel import tracking

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(1500)]
REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
# Rounds whose videos no test plays skip them (rendering is most of a smoke round's time on the CPU);
# the browser test's round records them.
NO_VIDEOS = ["-p", 'overrides={"videos": false}']


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def newest_pg_bindir() -> Path | None:
    """Debian's newest /usr/lib/postgresql/<version>/bin with an initdb (what services.sh uses)."""
    found = [p.parent for p in Path("/usr/lib/postgresql").glob("*/bin/initdb") if os.access(p, os.X_OK)]
    key = lambda b: tuple(int(x) if x.isdigit() else 0 for x in b.parent.name.split("."))  # noqa: E731
    return max(found, key=key) if found else None


PG_BIN = newest_pg_bindir()
BACKEND = "postgres" if PG_BIN else "sqlite"  # the module runs against PostgreSQL wherever it is installed


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    state = tmp_path_factory.mktemp("e2e")
    pp, mp, pgp = free_port(), free_port(), free_port()
    print(f"[e2e] MLflow backend: {BACKEND}"
          + (f" (private cluster of {PG_BIN}, port {pgp})" if PG_BIN
             else " (no initdb under /usr/lib/postgresql/*/bin)"))
    env = dict(os.environ, SECL_STATE=str(state), PREFECT_PORT=str(pp), MLFLOW_PORT=str(mp),
               BACKEND=BACKEND, SECL_PG_PORT=str(pgp),
               PREFECT_HOME=str(state / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(state / "prefect" / "storage"),
               PREFECT_API_URL=f"http://127.0.0.1:{pp}/api", MLFLOW_TRACKING_URI=f"http://127.0.0.1:{mp}",
               SECL_CACHE=str(state / "cache"), SECL_WORK_DIR=str(state / "work"), PREFECT_WORKER_QUERY_SECONDS="2",
               # a killed run is crashed 60 s after its last heartbeat, not 90: two at Prefect's fastest (30 s)
               SECL_ZOMBIE_AFTER_S="60", PREFECT_FLOWS_HEARTBEAT_FREQUENCY="30")
    env.pop("SECL_PROJECT_DIR", None)
    env.pop("SECL_PG_DATA", None)

    def sh(*cmd, check=True, timeout=900):
        r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
        if check and r.returncode != 0:
            raise AssertionError(f"{' '.join(cmd)} exited {r.returncode}\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}")
        return r

    try:
        sh("bash", "scripts/services.sh", "start", timeout=300)
        sh("bash", "scripts/services.sh", "worker", timeout=120)
        sh(str(BIN / "prefect"), "--no-prompt", "deploy", "--all", timeout=300)
        sh(str(BIN / "python"), "-m", "flows.cli", "ensure-automations", timeout=120)
        yield sh, env
    finally:
        sh("bash", "scripts/services.sh", "stop", check=False, timeout=120)
        for log in (state / "logs").glob("*.log"):
            if log.exists():  # postgres.log is a link into the cluster's data directory
                print(f"--- {log.name} (tail)\n" + "\n".join(log.read_text(errors="replace").splitlines()[-30:]))
        pg_path = state / "pg.path"
        if pg_path.exists():  # a data directory outside the state (/var/tmp fallback) is not tmp_path's to clean
            data = Path(pg_path.read_text().strip())
            if state not in data.parents:
                shutil.rmtree(data, ignore_errors=True)


def test_mlflow_backend_is_postgres(services):
    """The MLflow server stores runs in the private PostgreSQL cluster: an experiment created
    through the REST API is a row of `experiments` in database mlflow, read with psql."""
    if BACKEND != "postgres":
        pytest.skip("PostgreSQL is not installed (no initdb under /usr/lib/postgresql/*/bin); MLflow ran on sqlite")
    _, env = services
    state, uri = Path(env["SECL_STATE"]), env["MLFLOW_TRACKING_URI"]
    passfile = state / "pg.pgpass"
    assert passfile.stat().st_mode & 0o777 == 0o600
    assert not (state / "mlflow" / "mlflow.db").exists()
    client = MlflowClient(uri, uri)
    name = f"pg-probe-{uuid.uuid4().hex[:8]}"
    exp_id = client.create_experiment(name)
    try:
        r = subprocess.run(
            [str(PG_BIN / "psql"), "-X", "-tA", "-h", "127.0.0.1", "-p", env["SECL_PG_PORT"], "-U", "mlflow",
             "-d", "mlflow", "-c", f"SELECT experiment_id FROM experiments WHERE name = '{name}'"],
            env=dict(env, PGPASSFILE=str(passfile)), capture_output=True, text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == exp_id
    finally:
        client.delete_experiment(exp_id)


def test_deployments_have_the_nightly_schedule_and_concurrency_limit(services):
    sh, _ = services
    out = sh(str(BIN / "prefect"), "deployment", "inspect", "secl/loop").stdout
    assert "0 2 * * *" in out
    assert "'limit': 1" in out or '"limit": 1' in out or "concurrency_limit" in out
    assert "set_working_directory" in out and "SECL_PROJECT_DIR" in out  # resolved by the worker, not baked in


def test_pretrain_then_loop_through_the_worker(services):
    sh, env = services
    r = sh(str(BIN / "prefect"), "deployment", "run", "pretrain/offline", "-p", "profile=smoke", "--watch")
    assert "Completed" in r.stdout + r.stderr
    r = sh(str(BIN / "prefect"), "deployment", "run", "secl/loop", "-p", "profile=smoke", *NO_VIDEOS, "--watch")
    assert "Completed" in r.stdout + r.stderr

    uri = env["MLFLOW_TRACKING_URI"]
    client = MlflowClient(uri, uri)
    exp = client.get_experiment_by_name("secl-smoke")
    parents = client.search_runs([exp.experiment_id], "tags.`secl.kind` = 'loop'")
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0]
    # `-p overrides` changed `videos` only: every other param is the smoke profile's (work_dir is the worker's)
    from sentinel.config import loop_config

    expected = tracking.flat_params(loop_config("smoke", {"videos": False}))
    assert {k: parent.data.params.get(k) for k in expected if k != "work_dir"} == \
        {k: v for k, v in expected.items() if k != "work_dir"}
    assert parent.data.params["videos"] == "False" and json.loads(parent.data.tags["secl.overrides"]) == {
        "videos": False}
    rounds = client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert [r.data.tags["secl.round"] for r in rounds] == ["1"] and rounds[0].info.status == "FINISHED"
    rnd = rounds[0]
    assert any(k.startswith("sr/") for k in parent.data.metrics)
    assert {"matrix/matrix_table.json", "matrix/heatmap.png", "matrix/matrix.json"} <= {
        a.path for a in client.list_artifacts(parent.info.run_id, "matrix")}
    table = client.load_table(exp.experiment_id, "matrix/matrix_table.json", run_ids=[parent.info.run_id])
    assert sorted(set(table["round"])) == [0, 1] and set(table["setting"]) >= {"pick_nominal", "push_nominal"}
    adapters = {a.path for a in client.list_artifacts(rnd.info.run_id, "adapters")}
    assert {"adapters/online", "adapters/offline"} <= adapters
    online = {Path(a.path).name for a in client.list_artifacts(rnd.info.run_id, "adapters/online")}
    assert {"adapter_model.safetensors", "adapter_config.json"} <= online
    versions = client.search_model_versions("name = 'secl-policy-smoke'")
    assert sorted(int(v.version) for v in versions) == [1, 2]
    mv = client.get_model_version_by_alias("secl-policy-smoke", "deployed")
    assert int(mv.version) == 2 and mv.tags["round"] == "1"
    assert mv.tags["matrix_run_id"] == rnd.info.run_id
    arts = json.loads(sh(str(BIN / "prefect"), "artifact", "inspect", "secl-summary", "-o", "json").stdout)
    art = arts[0]["data"]  # the newest version of the key (the table view cuts long markdown)
    assert "Round x setting success rate" in art and "Round 1: finished" in art
    assert "Paired verdict, boundary (3 settings, 24 held-out episode pairs)" in art


# ---------------------------------------------------------------- faults, through the real worker

def api(env: dict, path: str, body: dict | None = None):
    url = env["PREFECT_API_URL"] + path
    r = requests.post(url, json=body or {}, timeout=30) if body is not None else requests.get(url, timeout=30)
    r.raise_for_status()
    return r.json()


def flow_run(env: dict, fid: str) -> dict:
    return api(env, f"/flow_runs/{fid}")


def subflows(env: dict, parent_id: str) -> list[dict]:
    tasks = api(env, "/task_runs/filter", {"flow_runs": {"id": {"any_": [parent_id]}}})
    ids = [t["id"] for t in tasks]
    return api(env, "/flow_runs/filter", {"flow_runs": {"parent_task_run_id": {"any_": ids}}}) if ids else []


def start_loop(sh, overrides: dict | None = None) -> str:
    params = ["-p", "profile=smoke", "-p", f"overrides={json.dumps({'videos': False, **(overrides or {})})}"]
    out = sh(str(BIN / "prefect"), "deployment", "run", "secl/loop", *params).stdout
    return re.search(r"UUID: ([0-9a-f-]{36})", out).group(1)


def wait_for(what: str, check, seconds: float, every: float = 2.0):
    deadline = time.time() + seconds
    while time.time() < deadline:
        got = check()
        if got:
            return got
        time.sleep(every)
    raise AssertionError(f"{what}: not within {seconds} s")


def pids_of_flow_run(fid: str) -> list[int]:
    pids = []
    for proc in Path("/proc").iterdir():
        if proc.name.isdigit():
            try:
                if f"PREFECT__FLOW_RUN_ID={fid}".encode() in (proc / "environ").read_bytes().split(b"\0"):
                    pids.append(int(proc.name))
            except OSError:
                continue
    return pids


def mlflow_runs(env: dict, filt: str):
    client = MlflowClient(env["MLFLOW_TRACKING_URI"], env["MLFLOW_TRACKING_URI"])
    exp = client.get_experiment_by_name("secl-smoke")
    return client, client.search_runs([exp.experiment_id], filt, order_by=["start_time ASC"])


FINAL = {"COMPLETED", "FAILED", "CRASHED", "CANCELLED"}


def test_a_killed_flow_run_ends_crashed_and_two_reruns_queue_reconcile_and_complete(services):
    """SIGKILL the flow-run process (as the OOM killer does) while it measures; then two loop runs
    started back to back: one waits for the other's concurrency slot (they never interleave), the
    first reconciles what the kill left, and both complete with no duplicate version or matrix row."""
    sh, env = services
    client, _ = mlflow_runs(env, "")
    versions_before = sorted(int(v.version) for v in client.search_model_versions("name = 'secl-policy-smoke'"))
    # 5 episodes per setting instead of 6: the deployed version's measurement is not in the cache
    fid = start_loop(sh, {"eval_episodes": 5, "work_dir": env["SECL_WORK_DIR"]})

    def measuring():
        running = api(env, "/task_runs/filter", {"task_runs": {"name": {"like_": "measure-"},
                                                               "state": {"type": {"any_": ["RUNNING"]}}}})
        return [t for t in running if t["flow_run_id"] != fid] and pids_of_flow_run(fid)

    wait_for("a measure task of the loop running", measuring, 300, every=0.5)
    (sub,) = subflows(env, fid)
    # the flow-run process itself (the worker starts it as `python -m prefect.engine`), not its children
    engine = [p for p in pids_of_flow_run(fid) if b"prefect.engine" in Path(f"/proc/{p}/cmdline").read_bytes()]
    assert engine, pids_of_flow_run(fid)
    for pid in engine:
        os.kill(pid, signal.SIGKILL)
    t_kill = time.time()

    # Prefect: the worker reports the parent Crashed; the heartbeat automation crashes the subflow
    wait_for("parent flow run Crashed", lambda: flow_run(env, fid)["state"]["type"] == "CRASHED", 120)
    state = wait_for("round subflow Crashed", lambda: (s := flow_run(env, sub["id"])["state"])["type"] == "CRASHED"
                     and s, 300, every=2)
    print(f"subflow Crashed {time.time() - t_kill:.0f} s after the kill: {state['message']}")

    # two reruns, back to back: whichever the worker picks first runs, the other waits for the slot;
    # one records videos, for the report test below
    first, second = start_loop(sh, {"videos": True}), start_loop(sh)
    seen_waiting, seen = [], set()

    def both_final():
        a, b = flow_run(env, first)["state"], flow_run(env, second)["state"]
        seen.add((a["name"], b["name"]))
        for running, other in ((a, b), (b, a)):
            if running["type"] == "RUNNING" and other["name"] == "AwaitingConcurrencySlot":
                seen_waiting.append(True)
        return a["type"] in FINAL and b["type"] in FINAL and (a, b)

    a, b = wait_for("both loop runs final", both_final, 900, every=1)
    assert a["type"] == b["type"] == "COMPLETED", (a, b)
    assert seen_waiting, f"neither run waited for the other; state names seen: {sorted(seen)}"

    # the killed runs were reconciled: FAILED with the reason, nothing left RUNNING
    client, everything = mlflow_runs(env, "")
    killed = [run for run in everything if run.data.tags.get("prefect.flow_run_id") in (fid, sub["id"])]
    assert {run.data.tags["secl.kind"] for run in killed} == {"loop", "round"}
    for run in killed:
        assert run.info.status == "FAILED", (run.data.tags, run.info.status)
        assert run.data.tags["secl.error"].startswith("reconciled: Prefect flow run")
    _, running = mlflow_runs(env, "attributes.status = 'RUNNING'")
    assert running == []

    # the two rounds ran one after the other, each from the version the previous one registered
    _, rounds = mlflow_runs(env, "tags.`secl.kind` = 'round'")
    parents = {p.info.run_id: p.data.tags["prefect.flow_run_id"]
               for p in mlflow_runs(env, "tags.`secl.kind` = 'loop'")[1]}
    ours = [r for r in rounds if parents.get(r.data.tags["mlflow.parentRunId"]) in (first, second)]
    assert len(ours) == 2
    r1, r2 = sorted(ours, key=lambda r: r.info.start_time)
    assert r1.info.end_time <= r2.info.start_time, "rounds interleaved"
    assert int(r2.data.tags["secl.round"]) == int(r1.data.tags["secl.round"]) + 1
    assert r2.data.tags["secl.deployed_version"] == r1.data.tags["secl.registered_version"]

    # no duplicate version or matrix row: two new versions, one matrix row per version
    versions = sorted(int(v.version) for v in client.search_model_versions("name = 'secl-policy-smoke'"))
    assert versions == versions_before + [versions_before[-1] + 1, versions_before[-1] + 2]
    mv = client.get_model_version_by_alias("secl-policy-smoke", "deployed")
    matrix, _ = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    assert list(matrix.index) == list(range(len(versions)))


def test_the_lineage_draws_lines_and_the_report_renders_in_a_browser(services, tmp_path):
    """Issue 10's check, after pretrain and three secl/loop rounds (the tests above; the last
    rerun recorded videos): the lineage run holds sr/<setting> at every round's step and MLflow's
    chart view draws them as lines; the HTML report (attached to the newest parent run, and from
    `python -m reports`) renders every section with no broken image and plays the videos."""
    from tests import browser

    sh, env = services
    uri = env["MLFLOW_TRACKING_URI"]
    client = MlflowClient(uri, uri)
    exp = client.get_experiment_by_name("secl-smoke")
    assert exp.tags["mlflow.experimentKind"] == "custom_model_development"
    lineage = client.search_runs([exp.experiment_id], "tags.`secl.kind` = 'lineage'")
    assert [run.info.run_name for run in lineage] == ["lineage-secl-policy-smoke"]
    lid = lineage[0].info.run_id
    mv = client.get_model_version_by_alias("secl-policy-smoke", "deployed")
    last = int(mv.tags["round"])
    assert last >= 2, mv.tags  # pretrain's round 0 and at least two deployed rounds: lines, not points
    assert sorted(m.step for m in client.get_metric_history(lid, "sr/pick_nominal")) == list(range(last + 1))
    assert sorted(m.step for m in client.get_metric_history(lid, "bwt")) == list(range(last + 1))
    assert lineage[0].data.params["variant"] == "main"
    rnd = client.search_runs([exp.experiment_id], "tags.`secl.kind` = 'round'", order_by=["start_time DESC"])[0]
    assert rnd.data.tags["mlflow.source.git.commit"] and rnd.data.params["round"] == str(last)
    from sentinel.roundlog import model_id

    model = client.get_logged_model(model_id(mv.source))  # the version's source is its LoggedModel
    assert model.params["secl.fusion"] == "ema" and model.params["round"] == str(last)
    assert any(m.key.startswith("sr/") for m in model.metrics) and any(m.key == "verdict/boundary/diff"
                                                                       for m in model.metrics)

    parent = client.search_runs([exp.experiment_id], "tags.`secl.kind` = 'loop'", order_by=["start_time DESC"])[0]
    attached = Path(client.download_artifacts(parent.info.run_id, "report/secl_report.html", str(tmp_path)))
    link = json.loads(sh(str(BIN / "prefect"), "artifact", "inspect", "secl-report", "-o", "json").stdout)[0]
    assert parent.info.run_id in link["data"] and "workflowType=machine_learning" in link["data"]
    out = tmp_path / "report"
    sh(str(BIN / "python"), "-m", "reports", "--experiment", "secl-smoke", "--out", str(out))
    from reports.html import SECTIONS

    for path, shot in ((attached, "report_attached.png"), (out / "secl_report.html", "report_cli.png")):
        page = browser.open_report(path, shot)
        assert page["broken_images"] == 0 and page["images"] >= 2, page
        assert set(SECTIONS) <= set(page["headings"]), page["headings"]
        assert f"Lineage secl-policy-smoke (variant main, deployed v{mv.version})" in page["headings"]
        assert f"round-{last} finished" in page["headings"]
        assert len(page["videos"]) >= 2 and min(page["videos"]) > 0, page["videos"]  # before and after, playable

    chart = browser.mlflow_metric_chart(tracking.ui_url(uri, exp.experiment_id, lid, "model-metrics"),
                                        "sr/pick_nominal", "mlflow_lineage_sr.png")
    assert "lineage-secl-policy-smoke" in chart["title"] + chart["text"]
    assert chart["line_points"] and max(chart["line_points"]) >= 2, chart["line_points"]  # a line, not a bar


def test_an_ablation_runs_its_arms_as_lineages_and_logs_table4_without_moving_the_main_alias(services):
    """`prefect deployment run ablation/arms`: each of the plain-LoRA arm's two replicates forks its
    own lineage from W_base; the final evaluation reads the sealed test block; the ablation run holds
    Table 4, the final verdict and every final episode; a second run resumes (no new round) and the
    main lineage's alias never moves."""
    sh, env = services
    client = MlflowClient(env["MLFLOW_TRACKING_URI"], env["MLFLOW_TRACKING_URI"])
    main_before = client.get_model_version_by_alias("secl-policy-smoke", "deployed").version
    params = json.dumps({"profile": "smoke", "arms": ["plain_lora", "sharpen", "none"], "rounds": 1, "replicates": 2,
                         "final": "test", "retries": 0,  # retries: tests/test_flow_integration.py
                         "overrides": {"videos": False}})
    for attempt in (1, 2):
        r = sh(str(BIN / "prefect"), "deployment", "run", "ablation/arms", "--params", params, "--watch")
        assert "Completed" in r.stdout + r.stderr, (attempt, r.stdout[-2000:], r.stderr[-2000:])
    _, rounds = mlflow_runs(env, "tags.`secl.variant` = 'plain_lora' and tags.`secl.kind` = 'round'")
    assert len(rounds) == 1 and rounds[0].data.tags["secl.model_name"] == "secl-policy-smoke-plain_lora"
    _, second = mlflow_runs(env, "tags.`secl.variant` = 'plain_lora-r1' and tags.`secl.kind` = 'round'")
    assert len(second) == 1 and second[0].data.tags["secl.model_name"] == "secl-policy-smoke-plain_lora-r1"
    assert second[0].data.params["collect.seed_block"] != rounds[0].data.params["collect.seed_block"]
    v1 = client.get_model_version("secl-policy-smoke-plain_lora", "1")
    assert v1.tags["forked_from"] == "secl-policy-smoke/v1"
    assert client.get_model_version_by_alias("secl-policy-smoke", "deployed").version == main_before
    _, runs = mlflow_runs(env, "tags.`secl.kind` = 'ablation'")
    assert len(runs) == 2 and all(r.info.status == "FINISHED" for r in runs)
    assert runs[-1].data.params["final"] == "test"
    exp = runs[-1].info.experiment_id
    t4 = client.load_table(exp, "ablation/table4.json", run_ids=[runs[-1].info.run_id])
    promoted = rounds[0].data.tags["secl.status"] == "finished"
    assert set(t4["variant"]) >= {"plain_lora"} and set(t4[t4.variant == "plain_lora"]["round"]) == (
        {0, 1} if promoted else {0})
    final = client.load_table(exp, "ablation/final.json", run_ids=[runs[-1].info.run_id])
    assert list(final["arm"]) == ["plain_lora", "plain_lora-r1", "sharpen", "none"] and set(final["block"]) == {"test"}
    assert final[final.arm == "sharpen"]["temperature"].item() in (0.75, 0.5, 0.3)
    assert list(final["promoted"][:2] + final["rejected"][:2]) == [1, 1]  # the one round each replicate ran
    assert "plain_lora/boundary_gain" in runs[-1].data.metrics
    pooled = client.load_table(exp, "ablation/replicates.json", run_ids=[runs[-1].info.run_id])
    assert set(pooled[pooled.scope == "boundary"]["arm"]) == {"plain_lora", "sharpen", "none"}
    aa = client.load_table(exp, "ablation/recollect_aa.json", run_ids=[runs[-1].info.run_id])
    assert list(aa[aa.scope == "boundary"][["a", "b"]].itertuples(index=False, name=None)) == \
        [("plain_lora", "plain_lora-r1")]
    assert_seed_namespaces_never_meet(client, exp)


def assert_seed_namespaces_never_meet(client: MlflowClient, exp: str) -> None:
    """From every episode the module's flow runs logged (pretrain, the loop's rounds and reruns,
    the ablation's replicates and final evaluation): each stage's seeds lie in its own namespace
    (envs/seeds.py), the sealed test block is read by the final evaluation only, and no two rounds,
    attempts or replicates collected on the same starts."""
    import pandas as pd

    from envs import seeds
    from envs.settings import load_grid

    base = {s.name: s.seed for s in load_grid("smoke").settings}
    round_runs = client.search_runs([exp], "tags.`secl.kind` = 'round'")
    ended = {r.info.run_id: r.data.tags.get("secl.model_name") for r in round_runs
             if r.data.tags.get("secl.status") in ("finished", "rejected")}
    stage_ns = {"select/episodes.json": "selection", "collect/episodes.json": "collection",
                "evaluation/episodes.json": "dev", "ablation/episodes.json": "test"}
    seen = []
    for artifact, ns in stage_ns.items():
        t = client.load_table(exp, artifact, extra_columns=["run_id"])
        assert len(t), artifact
        t = t.assign(stage=artifact, expected=ns)
        t["derived"] = [seeds.namespace_of(int(seed) - base[name]) for name, seed in zip(t.setting, t.seed)]
        assert (t.namespace == t.derived).all(), t[t.namespace != t.derived].head()  # the logged tag is the truth
        assert (t.namespace == ns).all(), (artifact, t[t.namespace != ns].head())
        seen.append(t)
    every = pd.concat(seen, ignore_index=True)
    per_ns = every.groupby(["setting", "namespace"])["seed"].apply(set)
    for name in every.setting.unique():
        spans = [per_ns[(name, ns)] for ns in stage_ns.values() if (name, ns) in per_ns]
        assert all(not (a & b) for i, a in enumerate(spans) for b in spans[i + 1:]), name
    # arms share W_base's starts on purpose (compared like for like); within a lineage no two rounds
    # or attempts, and across an arm's replicates no two lineages, collect on the same starts
    collect = every[(every.stage == "collect/episodes.json") & every.run_id.isin(list(ended))]
    collect = collect.assign(lineage=collect.run_id.map(ended))
    blocks = collect.groupby(["setting", "lineage", "run_id"])["seed"].apply(set)
    for (name, lineage), sets in blocks.groupby(level=[0, 1]):
        sets = list(sets)
        assert all(not (a & b) for i, a in enumerate(sets) for b in sets[i + 1:]), (name, lineage)
    assert collect.run_id.nunique() >= 3  # the loop's rounds, the reruns' and both replicates'
    # each round selects on its own starts (`selection.fresh_starts`); a retry re-selects on its round's
    rounds = {r.info.run_id: (r.data.tags.get("secl.model_name"), r.data.tags.get("secl.round")) for r in round_runs}
    select = every[(every.stage == "select/episodes.json") & every.run_id.isin(list(rounds))]
    select = select.assign(lineage=select.run_id.map(lambda i: rounds[i][0]),
                           round=select.run_id.map(lambda i: rounds[i][1]))
    by_round = select.groupby(["setting", "lineage", "round"])["seed"].apply(set)
    for (name, lineage), sets in by_round.groupby(level=[0, 1]):
        sets = list(sets)
        assert all(not (a & b) for i, a in enumerate(sets) for b in sets[i + 1:]), (name, lineage)
    assert select.groupby("lineage")["round"].nunique().max() >= 2
