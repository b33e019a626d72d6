"""Test-wide environment: isolated Prefect/MLflow/SECL state under one temporary directory.

Set before Prefect, MLflow or ManiSkill are imported, so subprocesses (Dask workers, the
Prefect worker, servers) inherit the same isolation.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest

_STATE = Path(tempfile.mkdtemp(prefix="secl-tests-"))
os.environ.setdefault("PREFECT_HOME", str(_STATE / "prefect"))
os.environ.setdefault("PREFECT_LOCAL_STORAGE_PATH", str(_STATE / "prefect" / "storage"))
os.environ["PREFECT_SERVER_ANALYTICS_ENABLED"] = "false"
os.environ.setdefault("PREFECT_LOGGING_TO_API_BATCH_INTERVAL", "0.5")
os.environ["MLFLOW_DISABLE_TELEMETRY"] = "true"
os.environ.setdefault("SECL_CACHE", str(_STATE / "cache"))
os.environ.setdefault("SECL_WORK_DIR", str(_STATE / "work"))
os.environ.setdefault("MS_SKIP_ASSET_DOWNLOAD_PROMPT", "1")
# flows called without a server start Prefect's ephemeral one; on 2 busy cores its default 20 s
# startup wait was measured too short (test_bad_input.test_alias_that_names_no_model timed out)
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

REPO = Path(__file__).resolve().parents[1]
SMOKE_CHECKPOINT = REPO / "tests" / "data" / "smoke_policy"


@pytest.fixture(scope="session")
def state_dir() -> Path:
    return _STATE


@pytest.fixture(scope="session")
def smoke_checkpoint() -> Path:
    if not (SMOKE_CHECKPOINT / "policy.json").exists():
        pytest.fail(f"missing committed test checkpoint {SMOKE_CHECKPOINT} (regenerate: make checkpoint)")
    return SMOKE_CHECKPOINT


@pytest.fixture(scope="session")
def sqlite_uri(tmp_path_factory):
    """`sqlite_uri(directory)`: an MLflow SQLite store at `directory/mlflow.db`, copied from one
    store whose schema was created (and migrated) once per session, which takes seconds each time."""
    import shutil

    from mlflow.tracking import MlflowClient

    template = tmp_path_factory.mktemp("mlflow-template") / "mlflow.db"
    MlflowClient(f"sqlite:///{template}", f"sqlite:///{template}").search_experiments()  # creates the schema

    def make(directory: Path, name: str = "mlflow.db") -> str:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(template, directory / name)
        return f"sqlite:///{directory / name}"

    return make


@pytest.fixture(scope="session")
def harness():
    """A temporary Prefect server for the flows of the whole session (Prefect's own test harness):
    one start-up instead of one per module; each module keeps its own MLflow store and model names."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield


@pytest.fixture(scope="session")
def dask_scheduler() -> str:
    """One local Dask cluster (2 spawned worker processes, as a flow run's own) that the flow tests
    pass as `runner.address`, so each flow run skips starting workers and importing torch and
    ManiSkill in them; the workers' env pools carry over between tests, as they do between the
    stages of one flow run. Tests that monkeypatch worker code use their own in-process cluster."""
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
                           host="127.0.0.1")
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


SERVER_FIXTURES = {"harness", "dask_scheduler"}
# The modules that take longest, first: `make test` runs modules on parallel workers (pytest-xdist,
# `--dist loadfile --no-loadscope-reorder`), each worker taking the next module as it frees up, so
# the long end-to-end chain starts at once instead of last.
LONGEST_FIRST = ("test_e2e.py", "test_faults.py", "test_remote_workers.py", "test_services.py",
                 "test_flow_integration.py")


def pytest_collection_modifyitems(items):
    """Tests that start a Prefect server or a Dask cluster through a fixture carry `server`, so
    `make test-fast` (`-m "not sim and not e2e and not server"`) runs neither; the longest modules
    are collected first."""
    for item in items:
        if SERVER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.server)
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable: file order otherwise
