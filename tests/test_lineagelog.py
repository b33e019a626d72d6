"""The lineage run (sentinel/lineagelog.py) on a real MLflow SQLite store: rounds become steps."""
from __future__ import annotations

import pytest
from mlflow.tracking import MlflowClient

from sentinel import forgetting, lineagelog


@pytest.fixture
def store(tmp_path, sqlite_uri):
    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    return client, client.create_experiment("lineage", artifact_location=str(tmp_path / "artifacts"))


def steps(client, run_id, key):
    return [(m.step, m.value) for m in sorted(client.get_metric_history(run_id, key), key=lambda m: m.step)]


def test_ensure_backfills_once_and_record_appends_a_step(store):
    client, exp = store
    m = forgetting.matrix_from_rows({0: {"a": 0.5, "b": 0.9}, 1: {"a": 0.7, "b": 0.8}})
    rid, created = lineagelog.ensure(client, exp, "pol", "main", m, {1: ["a"]}, {1: "2"})
    assert created and lineagelog.ensure(client, exp, "pol", "main", m, {1: ["a"]})[0] == rid
    assert lineagelog.ensure(client, exp, "other", "arm", m, {})[0] != rid  # one run per lineage

    m2 = forgetting.with_row(m, 2, {"a": 0.6, "b": 0.9})
    assert lineagelog.record(client, exp, "pol", "main", m2, {1: ["a"], 2: ["a", "b"]}, 2, "3") == rid

    assert steps(client, rid, "sr/a") == [(0, 0.5), (1, 0.7), (2, 0.6)]
    assert steps(client, rid, "forgetting/a") == [(0, 0.0), (1, 0.0), (2, pytest.approx(0.1))]
    assert steps(client, rid, "boundary_size") == [(0, 0.0), (1, 1.0), (2, 2.0)]
    assert steps(client, rid, "bwt")[-1] == (2, pytest.approx(((0.6 - 0.5) + (0.9 - 0.9)) / 2))
    assert steps(client, rid, "version") == [(1, 2.0), (2, 3.0)]
    run = client.get_run(rid)
    assert run.info.status == "FINISHED" and run.data.params == {"variant": "main", "model_name": "pol"}
    assert run.data.tags["secl.kind"] == "lineage" and "mlflow.source.git.commit" in run.data.tags


def test_a_setting_added_later_starts_at_its_first_round(store):
    client, exp = store
    m = forgetting.with_row(forgetting.matrix_from_rows({0: {"a": 0.5}}), 1, {"a": 0.6, "c": 0.2})
    rid, _ = lineagelog.ensure(client, exp, "pol", "main", m, {})
    assert steps(client, rid, "sr/c") == [(1, 0.2)]
