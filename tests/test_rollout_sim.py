"""Measure and collect with the committed smoke policy in real ManiSkill simulation."""
from __future__ import annotations

import numpy as np
import pytest

from envs.settings import load_grid
from sentinel import workers
from sentinel.config import CollectConfig

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def pick():
    return load_grid("smoke")["pick_nominal"]


def test_measure_is_reproducible(smoke_checkpoint, pick):
    a = workers.measure_setting(smoke_checkpoint, pick, 4)
    b = workers.measure_setting(smoke_checkpoint, pick, 4)
    assert (a.successes, a.episodes, a.mean_steps) == (b.successes, b.episodes, b.mean_steps)
    assert 0 < a.mean_steps <= pick.max_episode_steps


def test_multi_attempt_keeps_only_successes_from_starts_that_vary(smoke_checkpoint, pick):
    cfg = CollectConfig(strategy="multi_attempt", starts=6, attempts=3, temperature=1.5, budget=100)
    st = workers.collect_setting(smoke_checkpoint, pick, cfg)
    assert st.always_success_starts + st.never_success_starts + round(st.varying_start_fraction * st.starts) == 6
    by_start: dict[int, int] = {}
    for r in st.rollouts:
        assert r.success and r.obs.shape == (r.steps + 1, 32) and r.actions.shape == (r.steps, 4)
        by_start[r.env_seed] = by_start.get(r.env_seed, 0) + 1
    # a kept start succeeded on some attempts but not all
    assert all(1 <= n < cfg.attempts for n in by_start.values())
    assert len(by_start) == round(st.varying_start_fraction * st.starts)


def test_paper_strategy_keeps_every_success_up_to_budget(smoke_checkpoint, pick, tmp_path):
    cfg = CollectConfig(strategy="successes", starts=3, attempts=2, budget=3)
    st = workers.collect_setting(smoke_checkpoint, pick, cfg)
    assert st.kept == min(3, st.successes) and st.varying_start_fraction is None
    path = workers.save_rollouts(st.rollouts, tmp_path / "d.npz")
    back = workers.load_rollouts(path)
    assert [r.env_seed for r in back] == [r.env_seed for r in st.rollouts]
    for a, b in zip(back, st.rollouts):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)
