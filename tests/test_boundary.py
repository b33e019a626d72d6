"""Boundary rule and Wilson intervals."""
from __future__ import annotations

import pytest

from sentinel.boundary import SettingResult, select_boundary, wilson


def res(name: str, k: int, n: int = 10) -> SettingResult:
    return SettingResult(setting=name, successes=k, episodes=n)


def test_edges_are_inclusive():
    results = [res("a", 1), res("b", 2), res("c", 5), res("d", 8), res("e", 9), res("f", 4, 5), res("g", 1, 5)]
    assert select_boundary(results, 0.2, 0.8) == ["b", "c", "d", "f", "g"]


def test_empty_boundary():
    assert select_boundary([res("a", 0), res("b", 10)], 0.2, 0.8) == []


@pytest.mark.parametrize("lo,hi", [(0.9, 0.1), (-0.1, 0.5), (0.2, 1.2)])
def test_bad_band(lo, hi):
    with pytest.raises(ValueError, match="tau_low"):
        select_boundary([res("a", 5)], lo, hi)


def test_wilson_known_values():
    # reference values of the Wilson score interval (z = 1.96)
    lo, hi = wilson(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)


def test_wilson_contains_p_and_narrows_with_n():
    for k, n in [(1, 7), (3, 20), (45, 50)]:
        lo, hi = wilson(k, n)
        assert lo <= k / n <= hi
    assert (lambda a, b: a[1] - a[0] > b[1] - b[0])(wilson(5, 10), wilson(50, 100))


def test_wilson_rejects_bad_counts():
    with pytest.raises(ValueError, match="n must be > 0"):
        wilson(0, 0)
    with pytest.raises(ValueError, match="successes"):
        wilson(11, 10)
