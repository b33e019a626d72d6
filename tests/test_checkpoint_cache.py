"""Downloaded checkpoints are cached per model version *and* what it was registered from: two
stores (or a model deleted and registered again) hand out the same name and version number for
different weights, and the shared cache must serve each its own."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import mlflow
from mlflow.tracking import MlflowClient

from sentinel import tracking
from sentinel.checkpoint import checkpoint_digest

CKPT = Path("tests/data/smoke_policy")


def _register(root: Path, ckpt: Path, uri: str):
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("cache", artifact_location=str(root / "artifacts"))
    run = client.create_run(exp)
    mlflow.set_tracking_uri(uri)  # log_model and the registry resolve the logged model through them
    mlflow.set_registry_uri(uri)
    model_uri = tracking.log_policy(run.info.run_id, ckpt)
    mv = tracking.register(client, "pol", model_uri, "pol:v1", {"round": "0"}, run.info.run_id)
    return client, mv


def test_logging_the_policy_leaves_its_run_open(tmp_path, sqlite_uri):
    """A round logs its candidate mid-round: the run stays RUNNING (a crash after it is reconciled
    as FAILED by the next flow run, `flows/recovery.py`), not FINISHED by `mlflow.start_run`'s exit."""
    previous = mlflow.get_tracking_uri(), mlflow.get_registry_uri()
    try:
        client, _ = _register(tmp_path, CKPT, sqlite_uri(tmp_path))
        (run,) = client.search_runs([client.get_experiment_by_name("cache").experiment_id])
        assert run.info.status == "RUNNING"
    finally:
        mlflow.set_tracking_uri(previous[0])
        mlflow.set_registry_uri(previous[1])


def test_same_name_and_version_in_two_stores_get_their_own_weights(tmp_path, monkeypatch, sqlite_uri):
    monkeypatch.setenv("SECL_CACHE", str(tmp_path / "cache"))
    other = tmp_path / "other_policy"
    shutil.copytree(CKPT, other)
    meta = json.loads((other / "policy.json").read_text())
    (other / "policy.json").write_text(json.dumps(meta, indent=2) + "\n")  # same model, other bytes
    assert checkpoint_digest(other) != checkpoint_digest(CKPT)
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    previous = mlflow.get_tracking_uri(), mlflow.get_registry_uri()
    try:
        client_a, mv_a = _register(tmp_path / "a", CKPT, sqlite_uri(tmp_path / "a"))
        got_a = tracking.download_checkpoint(client_a, mv_a)
        client_b, mv_b = _register(tmp_path / "b", other, sqlite_uri(tmp_path / "b"))
        got_b = tracking.download_checkpoint(client_b, mv_b)
    finally:
        mlflow.set_tracking_uri(previous[0])
        mlflow.set_registry_uri(previous[1])
    assert (mv_a.name, str(mv_a.version)) == (mv_b.name, str(mv_b.version)) == ("pol", "1")
    assert checkpoint_digest(got_a) == checkpoint_digest(CKPT)
    assert checkpoint_digest(got_b) == checkpoint_digest(other)
