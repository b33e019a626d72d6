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


@pytest.fixture(scope="module")
def harness():
    """A temporary Prefect server for the flows of one test module (Prefect's own test harness)."""
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=120):
        yield
