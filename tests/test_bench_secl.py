"""bench.secl's final evaluation is cached per model, so resuming an ablation never re-simulates
a model it has judged; the A/A arm's second run of W_base is never served from the first."""
from __future__ import annotations

from concurrent.futures import Future

from bench import secl
from envs.settings import load_grid
from flows import stages
from sentinel.config import RolloutConfig

CKPT = "tests/data/smoke_policy"


class CountingPool:
    def __init__(self):
        self.calls = []

    def submit(self, fn, ckpt, setting, episodes, *rest):
        self.calls.append((setting.name, episodes))
        f = Future()
        f.set_result(("measured", setting.name, episodes, len(self.calls)))
        return f


def test_final_evaluation_is_cached_per_model_budget_and_repeat(tmp_path):
    settings = stages.grid_settings(load_grid("smoke"), None)
    budget = {s.name: 4 for s in settings}
    pool = CountingPool()
    first = secl.final_measure(pool, CKPT, settings, budget, RolloutConfig(), tmp_path)
    assert len(pool.calls) == len(settings)
    assert secl.final_measure(pool, CKPT, settings, budget, RolloutConfig(), tmp_path) == first
    assert len(pool.calls) == len(settings)                      # served from work/final/
    again = secl.final_measure(pool, CKPT, settings, budget, RolloutConfig(), tmp_path, repeat=1)
    assert len(pool.calls) == 2 * len(settings) and again != first  # the A/A run simulates again
    more = dict(budget, **{settings[0].name: 8})
    secl.final_measure(pool, CKPT, settings, more, RolloutConfig(), tmp_path)
    assert len(pool.calls) == 3 * len(settings)                  # another budget is another evaluation


def test_frontier_refuses_bad_input_before_any_compute(tmp_path, capsys):
    import pytest

    from bench import frontier

    (tmp_path / "online").mkdir()
    cases = [(["--online", str(tmp_path / "online"), "--boundary", "pick_nominal"], "adapter_config.json"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--alphas", "0.5,x"], "--alphas"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--alphas", "1.5"], "[1.5]"),
             (["--online", CKPT, "--boundary", "pick_nominal,pick_nowhere"], "pick_nowhere")]
    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "adapter_config.json").write_text("{}")
    for argv, needle in cases:
        argv = [a if a != CKPT else str(tmp_path / "fake") for a in argv]
        with pytest.raises(SystemExit):
            frontier.main(argv + ["--work", str(tmp_path / "w")])
        assert needle in capsys.readouterr().err
    assert not (tmp_path / "w").exists()  # nothing measured, nothing written
