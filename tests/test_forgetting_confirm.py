"""Forgetting confirmed on fresh seeds (`bench.forgetting`): the candidates come from the matrix
(mastered at some round, best round earliest on ties, unmeasured cells skipped), the confirmation
runs each setting's best round's model and the last model on the same starts of the confirm
namespace and nothing else, and the classes follow their written rule. Bad input is refused
before any compute."""
from __future__ import annotations

from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from bench import forgetting as bench
from envs import seeds
from envs.settings import Setting
from sentinel.boundary import Episode, SettingResult
from sentinel.forgetting import best_rounds, forgetting_class


def test_best_rounds_takes_mastered_settings_at_their_earliest_best_measure():
    m = pd.DataFrame({"a": [0.5, 0.9, 0.9, 0.7], "b": [0.3, 0.5, 0.6, 0.7], "c": [0.8, np.nan, 0.6, np.nan],
                      "d": [np.nan, np.nan, 0.85, 0.95]}, index=[0, 1, 2, 3])
    got = best_rounds(m, 0.8).set_index("setting")
    assert list(got.index) == ["a", "c", "d"]                      # b never reached 0.8
    assert got.loc["a", "best_round"] == 1 and got.loc["a", "sr_last"] == 0.7   # tie: the earliest
    assert (got.loc["c", "last_round"], got.loc["c", "sr_last"]) == (2, 0.6)   # the last *measured* cell
    assert got.loc["d", "best_round"] == 3                          # best at the last round


@pytest.mark.parametrize("diff,lo,hi,cls", [(-0.02, -0.08, 0.04, "kept"), (-0.15, -0.25, -0.05, "forgot"),
                                            (-0.08, -0.15, -0.01, "undecided"), (-0.12, -0.25, 0.01, "undecided"),
                                            (0.05, -0.02, 0.12, "kept")])
def test_forgetting_classes_follow_the_margin_rule(diff, lo, hi, cls):
    assert forgetting_class(diff, lo, hi, 0.10) == cls
    with pytest.raises(ValueError, match="margin"):
        forgetting_class(diff, lo, hi, 1.5)


def test_holm_adjusts_in_step_down_order():
    assert bench.holm([0.01, 0.04, 0.03]) == pytest.approx([0.03, 0.06, 0.06])
    assert bench.holm([0.5, 0.9]) == [1.0, 1.0]


class ModelPool:
    """An executor whose episodes succeed by a per-checkpoint rule of the seed (`Executor`)."""

    def __init__(self, rules):
        self.rules, self.calls = rules, []

    def submit(self, kind, model, setting, episodes, seed_offset=0, **rest):
        self.calls.append((model.checkpoint, setting.name, episodes, seed_offset))
        rule = self.rules[model.checkpoint]
        outcomes = [Episode(seed=setting.seed + seed_offset + i, success=rule(i), steps=5,
                            namespace=seeds.namespace_of(seed_offset + i)) for i in range(episodes)]
        f = Future()
        f.set_result(SettingResult(setting=setting.name, successes=sum(e.success for e in outcomes),
                                   episodes=episodes, outcomes=outcomes))
        return f


def test_confirm_pairs_each_best_round_with_the_last_on_confirm_seeds_only():
    best = pd.DataFrame([{"setting": "a", "best_round": 1, "sr_best": 0.9, "last_round": 3, "sr_last": 0.7},
                         {"setting": "b", "best_round": 0, "sr_best": 1.0, "last_round": 3, "sr_last": 0.8},
                         {"setting": "d", "best_round": 3, "sr_best": 0.95, "last_round": 3, "sr_last": 0.95}])
    settings = {n: Setting(name=n, family="pick_cube", seed=100 * (i + 1)) for i, n in enumerate("abd")}
    pool = ModelPool({"r0": lambda i: True, "r1": lambda i: i % 10 != 0, "r3": lambda i: i % 2 == 0})
    table, episodes = bench.confirm(best, {0: "r0", 1: "r1", 3: "r3"}, settings, pool, None, 40, 0.10, None)
    assert {c[3] for c in pool.calls} == {seeds.CONFIRM.start}           # the confirm namespace only
    assert sorted((c[0], c[1]) for c in pool.calls) == [("r0", "b"), ("r1", "a"), ("r3", "a"), ("r3", "b")]
    assert set(episodes["namespace"]) == {"confirm"}
    t = table.set_index("setting")
    assert t.loc["a", "diff"] == pytest.approx(0.5 - 0.9) and t.loc["a", "n"] == 40   # 20 of 40 vs 36 of 40
    assert t.loc["b", "lost"] == 20 and t.loc["b", "class"] == "forgot"
    assert t.loc["d", "n"] == 0 and t.loc["d", "class"] == "best at last round" and pd.isna(t.loc["d", "diff"])
    s = bench.summary(table, 0.10)
    assert (s["tested"], s["forgot"], s["best_at_last"], s["criterion_met"]) == (2, 2, 1, False)
    assert s["worst_drop"] == pytest.approx(0.5)
    assert "| a | 1 |" in bench.markdown_table(table)


def test_bad_input_is_refused_before_any_compute(tmp_path, capsys):
    (tmp_path / "store").mkdir()
    cases = [(["--work", str(tmp_path / "store")], "no mlflow.db"),
             (["--work", str(tmp_path / "store"), "--episodes", "0"], "--episodes"),
             (["--work", str(tmp_path / "store"), "--set", "rollout.flow_steps=0"], "flow_steps")]
    (tmp_path / "ok").mkdir()
    (tmp_path / "ok" / "mlflow.db").write_text("")
    cases += [(["--work", str(tmp_path / "ok"), "--margin", "1.5"], "--margin")]
    for argv, needle in cases:
        with pytest.raises(SystemExit):
            bench.main(argv)
        assert needle in capsys.readouterr().err


def test_the_grown_grid_round_benchmark_refuses_bad_input_before_any_compute(tmp_path, capsys, sqlite_uri):
    from mlflow.tracking import MlflowClient

    from bench import grown

    (tmp_path / "empty").mkdir()
    with pytest.raises(SystemExit):
        grown.main(["--work", str(tmp_path / "empty")])
    assert "no mlflow.db" in capsys.readouterr().err
    uri = sqlite_uri(tmp_path)                                    # a store with an experiment, no lineage
    MlflowClient(uri, uri).create_experiment("bench-secl", artifact_location=str(tmp_path / "artifacts"))
    store = Path(uri.removeprefix("sqlite:///")).parent
    with pytest.raises(SystemExit):
        grown.main(["--work", str(store), "--lineage", "nowhere"])
    assert "'nowhere' has no run" in capsys.readouterr().err


def test_trace_runs_every_rounds_model_on_the_same_confirm_starts():
    settings = {"a": Setting(name="a", family="pick_cube", seed=7)}
    pool = ModelPool({"r0": lambda i: True, "r1": lambda i: i % 4 != 0, "r2": lambda i: i % 2 == 0})
    got = bench.trace(["a"], {0: "r0", 1: "r1", 2: "r2"}, settings, pool, None, 20, None)
    assert list(got.index) == [0, 1, 2] and list(got["a"]) == [1.0, 0.75, 0.5]
    assert {c[3] for c in pool.calls} == {seeds.CONFIRM.start}
