"""The promotion gate's sequential non-inferiority test: its operating characteristic (the rates
the README promises) and that the simulation runs the same rule as `decide`."""
from __future__ import annotations

import numpy as np
import pytest

from sentinel.noninferiority import Q_MAX, NonInferiorityRule, operating_characteristic

RULE = NonInferiorityRule()
STEPS = (3, 12, 48)  # pairs per look: 1 mastered setting x 3 episodes .. 6 x 8
QS = (0.0, 0.02, 0.05, 0.1, 0.15, Q_MAX)


@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("q", QS)
def test_a_candidate_with_no_true_change_is_promoted_at_least_95_percent_of_the_time(q, step):
    oc = operating_characteristic(RULE, 0.0, q, step)
    assert oc["p_promote"] >= 0.95, oc


@pytest.mark.parametrize("step", STEPS)
@pytest.mark.parametrize("q", [q for q in QS if q >= 0.05])  # a 5-point loss needs 5% discordant pairs
def test_a_candidate_that_loses_5_points_is_rejected_at_least_80_percent_of_the_time(q, step):
    oc = operating_characteristic(RULE, -0.05, q, step)
    assert 1 - oc["p_promote"] >= 0.80, oc


def test_beyond_q_max_the_promise_no_longer_holds():
    """Q_MAX is where the rates stop holding, not an arbitrary line far inside them."""
    assert operating_characteristic(RULE, 0.0, 0.3, 12)["p_promote"] < 0.95


def test_the_simulation_agrees_with_decide_run_look_by_look():
    """The vectorised operating characteristic and `decide` stepped look by look (as the gate runs
    it) are the same rule: their promotion rates and pairs used agree within Monte Carlo error."""
    rng = np.random.default_rng(1)
    step, reps = 12, 1500
    for diff, q in ((0.0, 0.1), (-0.05, 0.15), (-0.03, 0.2)):
        promoted, used = 0, 0
        for _ in range(reps):
            wins = losses = n = 0
            while True:
                k = RULE.min_pairs if n == 0 else min(step, RULE.max_pairs - n)
                w, l_, _t = rng.multinomial(k, [(q + diff) / 2, (q - diff) / 2, 1 - q])
                wins, losses, n = wins + w, losses + l_, n + k
                d = RULE.decide(wins, losses, n)
                if d.outcome is not None:
                    break
            assert not d.capped or n == RULE.max_pairs
            promoted += d.outcome == "promote"
            used += n
        oc = operating_characteristic(RULE, diff, q, step)
        p = promoted / reps
        assert abs(p - oc["p_promote"]) < 4 * np.sqrt(oc["p_promote"] * (1 - oc["p_promote"]) / reps) + 0.005, (p, oc)
        assert abs(used / reps - oc["mean_pairs"]) < 0.08 * oc["mean_pairs"], (used / reps, oc)


def test_the_first_look_decides_the_clear_cases_and_waits_on_the_close_one():
    assert RULE.decide(0, 0, 90).outcome == "promote"          # no pair disagrees
    assert RULE.decide(0, 12, 90).outcome == "reject"          # 12 lost, none won: -13 points
    close = RULE.decide(0, 2, 90)                               # the fresh-machine round: 2 lost of 90
    assert close.outcome is None and close.diff == pytest.approx(-2 / 90)
    assert RULE.decide(0, 0, 60).outcome is None                 # before min_pairs nothing is decided
    capped = RULE.decide(10, 30, 720)
    assert capped.capped and capped.outcome == "reject" and "undecided at the cap" in RULE.describe(capped)
    assert RULE.decide(20, 30, 720).outcome == "promote"        # -1.4 points > -2.75 at the cap


def test_describe_names_the_test_the_pairs_and_the_evidence():
    text = RULE.describe(RULE.decide(1, 9, 150))
    assert "non-inferiority test on the mastered settings" in text
    assert "1 won, 9 lost of 150 pairs" in text and "SPRT llr" in text


@pytest.mark.parametrize("kwargs, field", [({"delta": 0}, "delta"), ({"alpha": 0.6}, "alpha"),
                                           ({"beta": 0}, "beta"), ({"min_pairs": 0}, "min_pairs"),
                                           ({"min_pairs": 100, "max_pairs": 50}, "max_pairs")])
def test_bad_settings_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        NonInferiorityRule(**kwargs)


def test_impossible_counts_are_refused():
    with pytest.raises(ValueError, match="wins="):
        RULE.decide(5, 6, 10)
    with pytest.raises(ValueError, match="impossible"):
        operating_characteristic(RULE, -0.05, 0.02, 12)
