"""The promotion gate (a pure rule on the pooled verdict rows) and the verdict stage on a real
MLflow SQLite store (no simulator)."""
from __future__ import annotations

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from flows.mlflow_log import MlflowRoundLog
from flows.registry import Deployed
from flows.runs import Round
from sentinel import verdict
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


def mastered_after(outcomes_before, lost: int, won: int = 0):
    """The candidate's outcomes on a mastered setting: `lost` of the deployed successes flipped to
    failures, `won` of its failures to successes."""
    out, left_l, left_w = [], lost, won
    for o in outcomes_before:
        if o and left_l:
            out.append(0)
            left_l -= 1
        elif not o and left_w:
            out.append(1)
            left_w -= 1
        else:
            out.append(o)
    return out


def big(name, n, sr, lost=0, won=0):
    """A mastered setting with n episodes at SR sr, before and after."""
    before = [1] * round(n * sr) + [0] * (n - round(n * sr))
    return result(name, before), result(name, mastered_after(before, lost, won))


def test_a_clear_loss_on_mastered_settings_is_rejected_by_the_sequential_test(run):
    client, rnd, log = run
    (m1b, m1a), (m2b, m2a) = big("m1", 60, 0.9, lost=8), big("m2", 60, 0.95, lost=6)
    before = [result("b1", [0] * 10 + [1] * 10), m1b, m2b]
    after_ = [result("b1", [1] * 5 + [0] * 5 + [1] * 10), m1a, m2a]
    j = gate.judge(before, after_, ["b1"], LoopConfig(), log)
    assert not j.promote and j.test.outcome == "reject" and not j.test.capped
    assert j.reason.startswith("rejected by the non-inferiority test on the mastered settings")
    assert "0 won, 14 lost of 120 pairs" in j.reason and "paired 95% CI of the change [-0." in j.reason
    m = client.get_run(rnd.run_id).data.metrics
    assert m["verdict/boundary/diff"] == pytest.approx(0.25) and m["verdict/boundary/n"] == 20
    assert m["verdict/mastered/n"] == 120 and m["gate/pairs"] == 120 and m["gate/promote"] == 0
    assert client.get_run(rnd.run_id).data.tags["secl.gate_reason"] == j.reason
    arts = {a.path for a in client.list_artifacts(rnd.run_id, "evaluation")}
    assert {"evaluation/episodes.json", "evaluation/verdict.json"} <= arts
    assert rnd.info["verdict"]["mastered"]["n"] == 120 and rnd.info["gate"]["test"]["losses"] == 14


def test_an_open_question_asks_for_more_pairs_and_the_extension_decides(run):
    """The fresh-machine round: 2 of 90 mastered pairs lost. The first look is open; the gate asks
    `extend` for gate.batch more episodes per mastered setting until the test decides."""
    _, _, log = run
    state = {}
    (m1b, m1a), (m2b, m2a), (m3b, m3a) = (big(f"m{i}", 30, 0.9) for i in (1, 2, 3))
    m1a = result("m1", mastered_after([1] * 27 + [0] * 3, lost=2))
    before = [result("b1", [0] * 10 + [1] * 10), m1b, m2b, m3b]
    after_ = [result("b1", [1] * 5 + [0] * 5 + [1] * 10), m1a, m2a, m3a]
    calls = []

    def extend(done, names, episodes):  # both models succeed on every further seed: no change
        calls.append((list(names), episodes))
        more = []
        for res in done:
            out = []
            for r in res:
                if r.setting in names:
                    start = r.episodes
                    eps = [Episode(seed=start + i, success=True, steps=5) for i in range(episodes)]
                    r = r.merged(SettingResult(setting=r.setting, successes=episodes, episodes=episodes, outcomes=eps))
                out.append(r)
            more.append(out)
        state["n"] = sum(r.episodes for r in more[0] if r.setting in names)
        return more

    assert LoopConfig().gate.min_pairs == 90
    j = gate.judge(before, after_, ["b1"], LoopConfig(), log, extend=extend)
    assert calls and all(c == (["m1", "m2", "m3"], 8) for c in calls)   # gate.batch episodes per setting
    assert j.promote and j.test.outcome == "promote" and j.test.n == state["n"] == 90 + 24 * len(calls)
    assert j.test.losses == 2 and j.test.wins == 0
    assert [r.episodes for r in j.after if r.setting.startswith("m")] == [30 + 8 * len(calls)] * 3
    # without an extension the pairs at hand are final: the point estimate (-2.2 points) promotes
    j = gate.judge(before[:1] + [m1b, m2b, m3b], after_[:1] + [m1a, m2a, m3a], ["b1"], LoopConfig(), log)
    assert j.promote and j.test.capped and j.test.n == 90


def test_a_disabled_gate_or_no_mastered_setting_promotes(run):
    _, _, log = run
    (m1b, m1a) = big("m1", 60, 0.9, lost=20)
    cfg = LoopConfig(gate=GateConfig(enabled=False))
    j = gate.judge([m1b], [m1a], [], cfg, log)
    assert j.promote and j.reason == "gate disabled" and j.test is None
    low = result("low", [0] * 20)
    j = gate.judge([BEFORE[0], low], [after(0)[0], low], ["b1"], LoopConfig(), log)
    assert j.promote and j.reason == "promoted: mastered settings no mastered setting to keep"


def pooled(boundary_low: float) -> dict[str, dict]:
    return {"boundary": {"diff": 0.05, "n": 60, "ci_low": boundary_low, "ci_high": 0.1}}


def test_the_gate_rule_is_a_pure_function_of_the_test_and_the_pooled_rows():
    from sentinel.noninferiority import NonInferiorityRule

    on = GateConfig()
    rule = NonInferiorityRule()
    keep, lose, open_ = rule.decide(1, 1, 120), rule.decide(0, 14, 120), rule.decide(0, 2, 90)
    assert keep.outcome == "promote" and lose.outcome == "reject" and open_.outcome is None
    assert gate.decide(lose, pooled(0.0), GateConfig(enabled=False)) == gate.Decision(True, "gate disabled", lose)
    assert gate.decide(keep, pooled(0.0), on).promote and gate.decide(None, {}, on).promote
    d = gate.decide(lose, pooled(0.0), on)
    assert not d.promote and "0 won, 14 lost of 120 pairs" in d.reason and "SPRT llr" in d.reason
    with pytest.raises(ValueError, match="undecided"):
        gate.decide(open_, pooled(0.0), on)
    # the boundary: noninferior (default) needs its interval's lower end above -delta ...
    assert gate.decide(keep, pooled(-0.04), on).promote
    d = gate.decide(keep, pooled(-0.06), on)
    assert not d.promote and "is not noninferior" in d.reason and "[-0.060, +0.100]" in d.reason
    # ... superior above 0, none never looks
    assert not gate.decide(keep, pooled(0.0), GateConfig(boundary="superior")).promote
    assert gate.decide(keep, pooled(0.01), GateConfig(boundary="superior")).promote
    assert gate.decide(keep, pooled(-0.9), GateConfig(boundary="none")).promote


def test_mastered_settings_are_the_deployed_models_outside_the_boundary():
    assert gate.mastered_settings(BEFORE, ["b1"], GateConfig()) == ["m1", "m2"]
    assert gate.mastered_settings(BEFORE, ["b1", "m2"], GateConfig(mastered=0.95)) == []


def test_gate_config_errors_name_the_field():
    with pytest.raises(ValueError, match="delta"):
        GateConfig(delta=0)
    with pytest.raises(ValueError, match="max_pairs"):
        GateConfig(min_pairs=100, max_pairs=50)
    with pytest.raises(ValueError, match="boundary"):
        GateConfig(boundary="better")


def family_results(stack_lost: int, pick_gained: int = 16):
    """A boundary where pick gains `pick_gained` of its 20 failures and stacking loses `stack_lost`
    of its 40 deployed successes on two settings, before and after."""
    pick_b = [0] * 20 + [1] * 20
    stack_b = [1] * 20 + [0] * 20
    before = [result("pick_a", pick_b), result("stack_a", stack_b), result("stack_b", stack_b)]
    after_ = [result("pick_a", [1] * pick_gained + pick_b[pick_gained:]),
              result("stack_a", [0] * (stack_lost // 2) + stack_b[stack_lost // 2:]),
              result("stack_b", [0] * (stack_lost - stack_lost // 2) + stack_b[stack_lost - stack_lost // 2:])]
    return before, after_


FAMILIES = {"pick_a": "pick_cube", "stack_a": "stack_cube", "stack_b": "stack_cube"}


def test_the_family_rule_rejects_a_round_that_buys_one_familys_gain_with_anothers_loss(run):
    client, rnd, log = run
    harm = LoopConfig(gate=GateConfig(families="harm"))
    before, after_ = family_results(stack_lost=10)          # stacking -12.5 points over 80 pairs, pick +40
    j = gate.judge(before, after_, ["pick_a", "stack_a", "stack_b"], harm, log, families=FAMILIES)
    assert not j.promote and j.reason.startswith("rejected: a task family lost (stack_cube -0.125 (2 settings, 80 "
                                                 "pairs, 0 gained / 10 lost, 97.5% CI")
    assert "Bonferroni over 2 families, family_alpha 0.05" in j.reason
    assert [f["scope"] for f in j.families] == ["pick_cube", "stack_cube"] and j.families[1]["n"] == 80
    m = client.get_run(rnd.run_id).data.metrics
    assert m["gate/family/stack_cube/diff"] == pytest.approx(-0.125) and m["gate/family/pick_cube/n"] == 40
    assert m["gate/promote"] == 0 and m["verdict/boundary/diff"] > 0   # the pooled boundary alone would promote
    # the same round under the default (families none) is promoted; its family rows are still logged
    j = gate.judge(before, after_, ["pick_a", "stack_a", "stack_b"], LoopConfig(), log, families=FAMILIES)
    assert j.promote and j.families[1]["ci_high"] < 0
    # a loss inside the noise (2 of 80) is no harm
    before, after_ = family_results(stack_lost=2)
    assert gate.judge(before, after_, ["pick_a", "stack_a", "stack_b"], harm, log, families=FAMILIES).promote


def test_family_intervals_are_bonferroni_over_the_families_present_and_need_every_settings_family():
    before, after_ = family_results(stack_lost=6)
    pairs = verdict.pair(before, after_)
    two = gate.family_verdicts(pairs, FAMILIES, GateConfig(), boot=4000)
    one = gate.family_verdicts(pairs[pairs.setting != "pick_a"], FAMILIES, GateConfig(), boot=4000)
    # with two families each interval is at 97.5%, wider than the one family's 95%
    assert two[1].ci_high - two[1].ci_low > one[0].ci_high - one[0].ci_low
    assert two[1].n == one[0].n == 80 and two[1].diff == one[0].diff == pytest.approx(-0.075)
    with pytest.raises(ValueError, match=r"no family for setting\(s\) \['pick_a'\]"):
        gate.family_verdicts(pairs, {"stack_a": "stack_cube", "stack_b": "stack_cube"}, GateConfig())
    with pytest.raises(ValueError, match="gate.families 'harm' needs the settings' families"):
        gate.judge(before, after_, ["pick_a"], LoopConfig(gate=GateConfig(families="harm")), None)
    # the pure rule: a harmed family rejects only with the rule on, after the mastered test
    rows = [v.as_dict() for v in two]
    rows[1] |= {"ci_high": -0.01}
    assert not gate.decide(None, {}, GateConfig(families="harm"), rows).promote
    assert gate.decide(None, {}, GateConfig(), rows).promote


def test_the_family_rule_rejects_a_candidate_with_no_true_change_at_most_five_percent_of_the_time():
    """Simulated frontier rounds (bench.gate's layout, four families): the Bonferroni intervals keep
    the family-wise false rejection under family_alpha; a clear loss on one family is caught."""
    from bench.gate import family_rejection

    assert family_rejection(q=0.15, loss=0.0, reps=150, seed=1) <= 0.06
    assert family_rejection(q=0.1, loss=0.3, reps=100, seed=2) >= 0.75  # stacking loses 30% of its successes
