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
