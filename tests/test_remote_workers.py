"""Remote workers: one smoke round against an existing Dask cluster (`runner.address`).

The test starts an MLflow server (artifacts served by the server), a `dask scheduler` and two
`dask worker` processes. The workers run in their own working directory with their own cache,
and the flow keeps its checkpoints under relative paths, so no checkpoint path the flow passes
exists where the workers run: every one (the deployed version, the unfused online adapter, the
fused candidate) must be fetched from MLflow by its URI.
"""
from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import requests
from mlflow.tracking import MlflowClient

from sentinel.config import TrackingConfig, loop_config

pytestmark = [pytest.mark.e2e, pytest.mark.timeout(900)]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_until(check, seconds: float, what: str) -> None:
    deadline = time.time() + seconds
    while time.time() < deadline:
        try:
            if check():
                return
        except Exception:  # noqa: BLE001 - not up yet
            pass
        time.sleep(0.5)
    raise AssertionError(f"{what} did not come up within {seconds} s")


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, harness):
    from prefect.settings import PREFECT_API_URL

    root = tmp_path_factory.mktemp("remote")
    mlflow_port, sched_port = free_port(), free_port()
    uri = f"http://127.0.0.1:{mlflow_port}"
    procs: list[subprocess.Popen] = []
    logs = root / "logs"
    logs.mkdir()

    def start(name: str, cmd: list[str], cwd: Path, env: dict) -> None:
        out = open(logs / f"{name}.log", "w")
        procs.append(subprocess.Popen(cmd, cwd=cwd, env=env, stdout=out, stderr=subprocess.STDOUT,
                                      start_new_session=True))

    # MLflow's set_tracking_uri / set_registry_uri (earlier tests) also export them: override both
    base = dict(os.environ, MLFLOW_SERVER_ENABLE_JOB_EXECUTION="false", MLFLOW_TRACKING_URI=uri,
                MLFLOW_REGISTRY_URI=uri)
    start("mlflow", [str(BIN / "mlflow"), "server", "--host", "127.0.0.1", "--port", str(mlflow_port),
                     "--workers", "1", "--backend-store-uri", f"sqlite:///{root}/mlflow.db",
                     "--artifacts-destination", str(root / "artifacts")], root, base)
    start("scheduler", [str(BIN / "dask"), "scheduler", "--host", "127.0.0.1", "--port", str(sched_port),
                        "--no-dashboard"], root, base)
    workdir = root / "workers"
    workdir.mkdir()
    worker_env = dict(base, SECL_CACHE="cache", PREFECT_API_URL=PREFECT_API_URL.value(),
                      PREFECT_HOME=str(workdir / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(workdir / "storage"))
    for i in range(2):
        start(f"worker-{i}", [str(BIN / "dask"), "worker", f"tcp://127.0.0.1:{sched_port}", "--nthreads", "1",
                              "--no-dashboard", "--name", f"remote-{i}"], workdir, worker_env)
    try:
        wait_until(lambda: requests.get(f"{uri}/health", timeout=2).ok, 90, "the MLflow server")
        from distributed import Client

        with Client(f"tcp://127.0.0.1:{sched_port}", timeout=60) as dc:
            dc.wait_for_workers(2, timeout=90)
        yield {"uri": uri, "address": f"tcp://127.0.0.1:{sched_port}", "workdir": workdir, "root": root}
    finally:
        for p in procs:
            try:
                os.killpg(p.pid, 15)
            except ProcessLookupError:
                pass
        for p in procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, 9)
        for log in sorted(logs.glob("*.log")):
            print(f"--- {log.name} (tail)\n" + "\n".join(log.read_text(errors="replace").splitlines()[-15:]))


def test_a_round_on_an_existing_dask_cluster_fetches_every_checkpoint(cluster, smoke_checkpoint, monkeypatch):
    from flows.pretrain import pretrain
    from flows.secl import secl

    flow_dir = cluster["root"] / "flow"
    flow_dir.mkdir()
    monkeypatch.chdir(flow_dir)
    monkeypatch.setenv("SECL_CACHE", "cache")  # relative: these paths do not exist in the workers' directory
    store = TrackingConfig(tracking_uri=cluster["uri"], experiment="secl-remote", model_name="secl-remote-policy")

    pre = {"tracking": store.model_dump(), "checkpoint": str(smoke_checkpoint), "work_dir": "work",
           "runner.address": cluster["address"]}
    assert pretrain("smoke", pre)["status"] == "trained"

    # Inputs no other test module uses: Prefect hands the flow's result storage to the tasks it
    # sends to Dask, so on this one machine an identical measurement cached by another module
    # would be reused instead of fetched and simulated.
    cfg = {"tracking": store.model_dump(), "work_dir": "work", "eval_episodes": 4, "collect.starts": 3,
           "runner.address": cluster["address"]}
    assert loop_config("smoke", cfg).evaluate_online
    out = secl("smoke", cfg)
    assert out["rounds"][0]["status"] == "finished", out

    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    rnd = client.get_run(out["rounds"][0]["run_id"])
    assert any(k.startswith("online_sr/") for k in rnd.data.metrics)  # the unfused adapter, measured remotely
    assert any(k.startswith("sr/") for k in rnd.data.metrics)
    ckdir = cluster["workdir"] / "cache" / "checkpoints"
    fetched = sorted(p.relative_to(ckdir).parts[0] for p in ckdir.rglob("policy.json"))
    # deployed v1, the online-merged checkpoint and the candidate, each by content digest
    assert len(set(fetched)) == 3, fetched
    assert not (cluster["workdir"] / "work").exists() and not (cluster["workdir"] / "cache" / "models").exists()
