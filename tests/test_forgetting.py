"""Forgetting metrics from the round x setting matrix."""
from __future__ import annotations

import pandas as pd
import pytest

from reports import figures
from reports.summary import markdown_summary
from sentinel import forgetting


def matrix() -> pd.DataFrame:
    return forgetting.matrix_from_rows({0: {"a": 0.5, "b": 0.9}, 1: {"a": 0.7, "b": 0.8}, 2: {"a": 0.6, "b": 0.9}})


def test_max_over_history_forgetting():
    f = forgetting.forgetting(matrix())
    assert f.loc[0].tolist() == [0.0, 0.0]
    assert f.loc[1].tolist() == pytest.approx([0.0, 0.1])
    assert f.loc[2].tolist() == pytest.approx([0.1, 0.0])  # a: best 0.7 before, now 0.6


def test_round_metrics():
    m = forgetting.round_metrics(matrix())
    assert m.loc[2, "mean_sr"] == pytest.approx(0.75)
    assert m.loc[1, "bwt"] == pytest.approx(((0.7 - 0.5) + (0.8 - 0.9)) / 2)
    assert m.loc[2, "max_forgetting"] == pytest.approx(0.1)


def test_long_form_round_trip():
    m = matrix()
    back = forgetting.from_long(forgetting.to_long(m))
    pd.testing.assert_frame_equal(back[m.columns], m, check_names=False)


def test_heatmap_and_markdown():
    fig = figures.heatmap(matrix())
    assert len(fig.axes) == 2  # image + colorbar
    md = markdown_summary(matrix(), {1: ["a"]})
    assert "| 1 | 0.70* | 0.80 |" in md and "BWT" in md


def test_a_row_with_new_settings_adds_columns_and_drops_nothing():
    m = forgetting.with_row(matrix(), 3, {"a": 0.4, "c": 0.2, "d": 1.0})  # b not measured, c and d new
    assert list(m.index) == [0, 1, 2, 3] and set(m.columns) == {"a", "b", "c", "d"}
    assert m.loc[3, "a"] == 0.4 and m.loc[3, "c"] == 0.2 and m.loc[3, "d"] == 1.0
    assert pd.isna(m.loc[3, "b"]) and m.loc[:2, ["c", "d"]].isna().all().all()
    assert m.loc[:2, ["a", "b"]].equals(matrix().loc[:2, ["a", "b"]])  # history untouched
    # the long form (what is logged and carried forward) keeps every measured cell, and no empty one
    long = forgetting.to_long(m)
    assert len(long) == 6 + 3
    # forgetting and BWT still come out finite; a setting first seen now has no forgetting
    f = forgetting.forgetting(m)
    assert f.loc[3, "c"] == 0.0 and f.loc[3, "a"] == pytest.approx(0.3)
    assert forgetting.round_metrics(m).notna().all().all()


def test_grid_change_names_added_and_removed_settings():
    assert forgetting.grid_change(matrix(), ["a", "c"]) == {"added": ["c"], "removed": ["b"]}
    assert forgetting.grid_change(matrix(), ["b", "a"]) == {"added": [], "removed": []}


def test_transfer_follows_the_written_definitions() -> None:
    m = forgetting.matrix_from_rows({0: {"a": 0.5, "b": 0.4, "c": 0.9}, 1: {"a": 0.7, "b": 0.5, "c": 0.9},
                                     2: {"a": 0.6, "b": 0.8, "c": 0.8}})
    t = forgetting.transfer(m, {1: ["a"], 2: ["b", "a"]}).set_index("setting")
    assert list(t.index) == ["a", "b"]                                   # c never trained
    assert t.loc["a", "first_round"] == 1 and t.loc["b", "first_round"] == 2
    assert t.loc["a", "fwt"] == pytest.approx(0.2) and t.loc["a", "pre"] == pytest.approx(0.0)
    assert t.loc["a", "nbt"] == pytest.approx(0.1) and t.loc["a", "auc"] == pytest.approx(0.65)
    assert t.loc["a", "bwt"] == pytest.approx(-0.1)
    assert t.loc["b", "pre"] == pytest.approx(0.1) and t.loc["b", "fwt"] == pytest.approx(0.4)
    assert pd.isna(t.loc["b", "nbt"]) and t.loc["b", "auc"] == pytest.approx(0.8)  # trained in the last round
    assert forgetting.transfer(m, {}).empty


def test_a_setting_that_joins_later_counts_from_its_first_measure():
    m = pd.DataFrame({"a": [0.5, 0.6, 0.7], "b": [float("nan"), 0.4, 0.2]}, index=pd.Index([0, 1, 2], name="round"))
    r = forgetting.round_metrics(m)
    assert r.loc[1, "bwt"] == pytest.approx((0.1 + 0.0) / 2)  # b's baseline is its own round-1 SR
    assert r.loc[2, "bwt"] == pytest.approx((0.2 - 0.2) / 2)
    assert r.loc[2, "max_forgetting"] == pytest.approx(0.2) and r.loc[1, "mean_sr"] == pytest.approx(0.5)
