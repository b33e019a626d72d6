"""Sequential boundary test: early stops, the cap, monotonicity, validation, error rate."""
from __future__ import annotations

import random

import pytest

from sentinel.boundary import SettingResult, select_boundary
from sentinel.sequential import SequentialRule, classify, decide

RULE = SequentialRule()  # the defaults: band [0.2, 0.8], delta 0.15, alpha 0.05, batch 6, budget 30
ORDER = {"below": 0, "inside": 1, "above": 2}


def test_certain_streams_stop_early():
    assert RULE.run([False] * 30) == ("below", 12)
    assert RULE.run([True] * 30) == ("above", 12)
    assert RULE.run([True, False] * 15)[0] == "inside"
    assert RULE.run([True, False] * 15)[1] < 30


def test_no_decision_before_any_episode():
    assert RULE.decide(0, 0) is None
    assert RULE.next_batch(0) == 6


def test_never_exceeds_budget():
    rule = SequentialRule(batch=6, max_episodes=31)  # the last batch is cut to 1
    assert [rule.next_batch(n) for n in (0, 24, 30, 31, 40)] == [6, 6, 1, 0, 0]
    rng = random.Random(0)
    for p in (0.15, 0.2, 0.8, 0.85):
        for _ in range(200):
            _, used = rule.run(rng.random() < p for _ in range(31))
            assert used <= 31
            assert used % 6 == 0 or used == 31


def test_stream_too_short_raises():
    with pytest.raises(ValueError, match="ended undecided after 6"):
        RULE.run([True, False, True, False, True, True])


@pytest.mark.parametrize("lo,hi", [(0.2, 0.8), (0.0, 0.5), (0.5, 1.0), (0.3, 0.3)])
def test_cap_is_select_boundarys_rule(lo, hi):
    """At the budget the class is the point estimate's, edges inclusive: 6/30 and 24/30 are inside."""
    for s in range(31):
        inside = select_boundary([SettingResult(setting="h", successes=s, episodes=30)], lo, hi) == ["h"]
        got = decide(s, 30, lo, hi)
        assert (got == "inside") == inside
        assert got == classify(s, 30, lo, hi)
        assert got == ("below" if s / 30 < lo else "above" if s / 30 > hi else "inside")


@pytest.mark.parametrize("rule", [RULE, SequentialRule(tau_low=0.4, tau_high=0.6),
                                  SequentialRule(alpha=0.2, delta=0.05)])
def test_more_successes_never_lower_the_class(rule):
    for n in range(1, 31):
        decided = [ORDER[d] for s in range(n + 1) if (d := rule.decide(s, n)) is not None]
        assert decided == sorted(decided), f"n={n}: {decided}"


def test_empty_classes_at_the_edges():
    """With tau_low = 0 nothing is below, with tau_high = 1 nothing is above: all-fail / all-succeed are inside."""
    assert SequentialRule(tau_low=0.0).run([False] * 30)[0] == "inside"
    assert SequentialRule(tau_high=1.0).run([True] * 30)[0] == "inside"


@pytest.mark.parametrize("field,value", [("tau_low", 1.5), ("tau_low", -0.1), ("tau_high", 1.2), ("delta", 0.0),
                                         ("delta", 0.6), ("alpha", 0.0), ("alpha", 0.5), ("max_episodes", 0),
                                         ("batch", 0)])
def test_bad_arguments_name_the_field(field, value):
    with pytest.raises(ValueError, match=rf"sequential: {field} must .* got {value}"):
        SequentialRule(**{field: value})
    if field != "batch":
        with pytest.raises(ValueError, match=rf"sequential: {field} must .* got {value}"):
            decide(3, 6, **{"tau_low": 0.2, "tau_high": 0.8, field: value})


def test_bad_counts_and_band():
    with pytest.raises(ValueError, match="tau_low must be <= tau_high, got 0.8 > 0.2"):
        SequentialRule(tau_low=0.8, tau_high=0.2)
    with pytest.raises(ValueError, match=r"successes must be in \[0, 6\], got 7"):
        RULE.decide(7, 6)
    with pytest.raises(ValueError, match="n must be >= 0, got -1"):
        RULE.next_batch(-1)


def test_exact_operating_characteristic_matches_simulation():
    rng = random.Random(1)
    for p in (0.1, 0.3, 0.75):
        probs, episodes = RULE.operating_characteristic(p)
        assert sum(probs.values()) == pytest.approx(1.0)
        runs = [RULE.run(rng.random() < p for _ in range(30)) for _ in range(4000)]
        # 4000 trials: the standard error of a frequency is <= 0.008, of the mean episodes <= 0.15
        for cls in probs:
            assert sum(d == cls for d, _ in runs) / 4000 == pytest.approx(probs[cls], abs=0.03)
        assert sum(n for _, n in runs) / 4000 == pytest.approx(episodes, abs=0.6)


def test_error_outside_the_indifference_zone_within_alpha():
    """The stated guarantee: exactly <= alpha for p at least delta from both thresholds, and a seeded
    simulation agrees (3,000 trials per p: standard error 0.004 at 5%, slack 0.015 is ~3.7 of them)."""
    assert RULE.worst_error() <= RULE.alpha
    rng = random.Random(0)
    for p in (0.0, 0.05, 0.35, 0.5, 0.65, 0.95, 1.0):
        truth = classify(p, 1, RULE.tau_low, RULE.tau_high)
        wrong = sum(RULE.run(rng.random() < p for _ in range(30))[0] != truth for _ in range(3000))
        assert wrong / 3000 <= RULE.alpha + 0.015, f"p={p}: {wrong / 3000}"


def test_too_small_a_zone_is_not_covered():
    """The budget caps what can be promised: the fixed 30-episode rule errs 7.7% at p = 0.3, so with
    delta = 0.1 the exact worst case exceeds 5% whatever alpha is."""
    assert SequentialRule(delta=0.1, alpha=0.01).worst_error() > 0.05


def test_stopped_counts_give_the_same_class_to_select_boundary():
    """A decision never contradicts the point estimate it stopped on, so a SettingResult of the
    stopped counts goes through select_boundary with the same answer."""
    for n in range(1, 31):
        for s in range(n + 1):
            if (d := RULE.decide(s, n)) is not None:
                boundary = select_boundary([SettingResult(setting="h", successes=s, episodes=n)], 0.2, 0.8)
                assert (d == "inside") == (boundary == ["h"]), (s, n, d)
