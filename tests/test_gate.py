"""The promotion gate (a pure rule on the pooled verdict rows) and the verdict stage on a real
MLflow SQLite store (no simulator)."""
from __future__ import annotations

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from flows.mlflow_log import MlflowRoundLog
from flows.registry import Deployed
from flows.runs import Round
from sentinel.boundary import Episode, SettingResult
from sentinel.config import GateConfig, LoopConfig
from sentinel.secl import gate


def result(name, outcomes):
    eps = [Episode(seed=i, success=bool(s), steps=5) for i, s in enumerate(outcomes)]
    return SettingResult(setting=name, successes=sum(outcomes), episodes=len(eps), outcomes=eps)


@pytest.fixture
def run(tmp_path, sqlite_uri):
    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("gate", artifact_location=str(tmp_path / "artifacts"))
    rid = client.create_run(exp).info.run_id
    deployed = Deployed("3", 2, "ck", "d", "models:/m/3", pd.DataFrame(), {})
    rnd = Round(rid, 3, "parent")
    return client, rnd, MlflowRoundLog(client, rnd, deployed, LoopConfig())


BEFORE = [result("b1", [0] * 10 + [1] * 10), result("m1", [1] * 18 + [0] * 2), result("m2", [1] * 20),
          result("low", [0] * 20)]


def after(m_lost: int, b_gained: int = 5):
    return [result("b1", [1] * b_gained + [0] * (10 - b_gained) + [1] * 10),
            result("m1", [0] * m_lost + [1] * (18 - m_lost) + [0] * 2), result("m2", [1] * 20), result("low", [0] * 20)]


def test_a_drop_on_mastered_settings_beyond_max_drop_is_rejected(run):
    client, rnd, log = run
    j = gate.judge(BEFORE, after(m_lost=2), ["b1"], LoopConfig(), log)
    assert not j.promote and "lost 0.050 pooled" in j.reason and "gate.max_drop 0.02" in j.reason
    m = client.get_run(rnd.run_id).data.metrics
    assert m["verdict/boundary/diff"] == pytest.approx(0.25) and m["verdict/boundary/n"] == 20
    assert m["verdict/mastered/diff"] == pytest.approx(-0.05) and m["verdict/mastered/n"] == 40  # m1 and m2
    assert "verdict/low/diff" not in m and m["verdict/diff/low"] == 0       # below the band: neither group
    arts = {a.path for a in client.list_artifacts(rnd.run_id, "evaluation")}
    assert {"evaluation/episodes.json", "evaluation/verdict.json"} <= arts
    assert rnd.info["verdict"]["mastered"]["n"] == 40


def test_a_drop_within_max_drop_or_a_disabled_gate_promotes(run):
    _, _, log = run
    assert gate.judge(BEFORE, after(m_lost=0), ["b1"], LoopConfig(), log).promote
    cfg = LoopConfig(gate=GateConfig(max_drop=0.05))
    assert gate.judge(BEFORE, after(m_lost=2), ["b1"], cfg, log).promote   # exactly at the limit
    cfg = LoopConfig(gate=GateConfig(enabled=False))
    j = gate.judge(BEFORE, after(m_lost=10), ["b1"], cfg, log)
    assert j.promote and j.reason == "gate disabled"


def pooled(diff: float, n: int = 40) -> dict[str, dict]:
    return {"boundary": {"diff": 0.25, "n": 20, "ci_low": 0.1, "ci_high": 0.4},
            "mastered": {"diff": diff, "n": n, "ci_low": diff - 0.03, "ci_high": diff + 0.03}}


def test_the_gate_rule_is_a_pure_function_of_the_pooled_rows():
    on = GateConfig()  # max_drop 0.02
    assert gate.decide(pooled(-0.5), GateConfig(enabled=False)) == gate.Decision(True, "gate disabled")
    # no mastered settings: no drop, whatever the boundary did
    no_mastered = {"boundary": pooled(0.0)["boundary"]}
    assert gate.decide(no_mastered, on).promote and gate.decide({}, on).promote
    assert gate.decide(no_mastered, on).reason == "mastered settings changed by -0.000 pooled (gate.max_drop 0.02)"
    # within max_drop (and exactly at it) promotes; a gain promotes
    assert gate.decide(pooled(-0.01), on) == gate.Decision(True, "mastered settings changed by -0.010 pooled "
                                                                 "(gate.max_drop 0.02)")
    assert gate.decide(pooled(-0.02), on).promote and gate.decide(pooled(0.1), on).promote
    # beyond it is rejected, with the pooled drop, pairs and interval in the reason
    d = gate.decide(pooled(-0.05), on)
    assert d == gate.Decision(False, "mastered settings lost 0.050 pooled (paired, 40 episodes, 95% CI of the change "
                                     "[-0.080, -0.020]) > gate.max_drop 0.02")
    assert gate.decide(pooled(-0.05), GateConfig(max_drop=0.05)).promote


def test_mastered_settings_are_the_deployed_models_outside_the_boundary():
    assert gate.mastered_settings(BEFORE, ["b1"], GateConfig()) == ["m1", "m2"]
    assert gate.mastered_settings(BEFORE, ["b1", "m2"], GateConfig(mastered=0.95)) == []


def test_gate_config_errors_name_the_field():
    with pytest.raises(ValueError, match="max_drop"):
        GateConfig(max_drop=-0.1)
