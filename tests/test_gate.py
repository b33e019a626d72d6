"""The promotion gate and the verdict stage on a real MLflow SQLite store (no simulator)."""
from __future__ import annotations

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from flows import stages
from sentinel.boundary import Episode, SettingResult
from sentinel.config import GateConfig, LoopConfig


def result(name, outcomes):
    eps = [Episode(seed=i, success=bool(s), steps=5) for i, s in enumerate(outcomes)]
    return SettingResult(setting=name, successes=sum(outcomes), episodes=len(eps), outcomes=eps)


@pytest.fixture
def run(tmp_path, sqlite_uri):
    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("gate", artifact_location=str(tmp_path / "artifacts"))
    rid = client.create_run(exp).info.run_id
    deployed = stages.Deployed("3", 2, "ck", "d", "models:/m/3", pd.DataFrame(), {})
    return client, stages.Round(rid, 3, "parent"), deployed


BEFORE = [result("b1", [0] * 10 + [1] * 10), result("m1", [1] * 18 + [0] * 2), result("m2", [1] * 20),
          result("low", [0] * 20)]


def after(m_lost: int, b_gained: int = 5):
    return [result("b1", [1] * b_gained + [0] * (10 - b_gained) + [1] * 10),
            result("m1", [0] * m_lost + [1] * (18 - m_lost) + [0] * 2), result("m2", [1] * 20), result("low", [0] * 20)]


def test_a_drop_on_mastered_settings_beyond_max_drop_is_rejected(run):
    client, rnd, dep = run
    j = stages.judge(client, rnd, LoopConfig(), dep, BEFORE, after(m_lost=2), ["b1"])
    assert not j.promote and "lost 0.050 pooled" in j.reason and "gate.max_drop 0.02" in j.reason
    m = client.get_run(rnd.run_id).data.metrics
    assert m["verdict/boundary/diff"] == pytest.approx(0.25) and m["verdict/boundary/n"] == 20
    assert m["verdict/mastered/diff"] == pytest.approx(-0.05) and m["verdict/mastered/n"] == 40  # m1 and m2
    assert "verdict/low/diff" not in m and m["verdict/diff/low"] == 0       # below the band: neither group
    arts = {a.path for a in client.list_artifacts(rnd.run_id, "evaluation")}
    assert {"evaluation/episodes.json", "evaluation/verdict.json"} <= arts
    assert rnd.info["verdict"]["mastered"]["n"] == 40


def test_a_drop_within_max_drop_or_a_disabled_gate_promotes(run):
    client, rnd, dep = run
    assert stages.judge(client, rnd, LoopConfig(), dep, BEFORE, after(m_lost=0), ["b1"]).promote
    cfg = LoopConfig(gate=GateConfig(max_drop=0.05))
    assert stages.judge(client, rnd, cfg, dep, BEFORE, after(m_lost=2), ["b1"]).promote   # exactly at the limit
    cfg = LoopConfig(gate=GateConfig(enabled=False))
    j = stages.judge(client, rnd, cfg, dep, BEFORE, after(m_lost=10), ["b1"])
    assert j.promote and j.reason == "gate disabled"


def test_gate_config_errors_name_the_field():
    with pytest.raises(ValueError, match="max_drop"):
        GateConfig(max_drop=-0.1)
