"""End to end, as a user runs it: real Prefect server, real MLflow server, a process worker,
`prefect deploy`, `prefect deployment run pretrain/offline` and `secl/loop` (smoke profile),
then assertions on the MLflow store. Uses scripts/services.sh, the same script `make demo` runs.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(1500)]
REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    state = tmp_path_factory.mktemp("e2e")
    pp, mp = free_port(), free_port()
    env = dict(os.environ, SECL_STATE=str(state), PREFECT_PORT=str(pp), MLFLOW_PORT=str(mp),
               PREFECT_HOME=str(state / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(state / "prefect" / "storage"),
               PREFECT_API_URL=f"http://127.0.0.1:{pp}/api", MLFLOW_TRACKING_URI=f"http://127.0.0.1:{mp}",
               SECL_CACHE=str(state / "cache"), SECL_WORK_DIR=str(state / "work"), PREFECT_WORKER_QUERY_SECONDS="2")
    env.pop("SECL_PROJECT_DIR", None)

    def sh(*cmd, check=True, timeout=900):
        r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=timeout)
        if check and r.returncode != 0:
            raise AssertionError(f"{' '.join(cmd)} exited {r.returncode}\n{r.stdout[-4000:]}\n{r.stderr[-4000:]}")
        return r

    try:
        sh("bash", "scripts/services.sh", "start", timeout=300)
        sh("bash", "scripts/services.sh", "worker", timeout=120)
        sh(str(BIN / "prefect"), "--no-prompt", "deploy", "--all", timeout=300)
        yield sh, env
    finally:
        sh("bash", "scripts/services.sh", "stop", check=False, timeout=120)
        for log in (state / "logs").glob("*.log"):
            print(f"--- {log.name} (tail)\n" + "\n".join(log.read_text(errors="replace").splitlines()[-30:]))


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
    r = sh(str(BIN / "prefect"), "deployment", "run", "secl/loop", "-p", "profile=smoke", "--watch")
    assert "Completed" in r.stdout + r.stderr

    uri = env["MLFLOW_TRACKING_URI"]
    client = MlflowClient(uri, uri)
    exp = client.get_experiment_by_name("secl-smoke")
    parents = client.search_runs([exp.experiment_id], "tags.`secl.kind` = 'loop'")
    assert len(parents) == 1 and parents[0].info.status == "FINISHED"
    parent = parents[0]
    rounds = client.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{parent.info.run_id}'")
    assert [r.data.tags["secl.round"] for r in rounds] == ["1"] and rounds[0].info.status == "FINISHED"
    rnd = rounds[0]
    assert any(k.startswith("sr.") for k in parent.data.metrics)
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
    art = sh(str(BIN / "prefect"), "artifact", "inspect", "secl-summary").stdout
    assert "Round x setting success rate" in art and "Round 1: finished" in art
