"""Forgetting metrics from the round x setting matrix."""
from __future__ import annotations

import pandas as pd
import pytest

from reports import forgetting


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
    fig = forgetting.heatmap(matrix())
    assert len(fig.axes) == 2  # image + colorbar
    md = forgetting.markdown_summary(matrix(), {1: ["a"]})
    assert "| 1 | 0.70* | 0.80 |" in md and "BWT" in md
