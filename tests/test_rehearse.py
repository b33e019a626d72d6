"""Rehearsal (`collect.rehearse`, sentinel/secl/rehearse.py): the deployed model's successes in its
mastered settings join the round's training set, collected on the round's own collection block."""
from __future__ import annotations

from concurrent.futures import Future

import numpy as np
import pytest

from envs import seeds
from envs.settings import load_grid
from sentinel import workers
from sentinel.boundary import Episode, SettingResult
from sentinel.config import loop_config
from sentinel.rollout import Rollout
from sentinel.secl import measure, rehearse
from sentinel.secl.collect import Dataset
from sentinel.secl.executor import Model
from sentinel.secl.round import run_round
from sentinel.workers import CollectStats


def roll(setting: str, seed: int, steps: int = 3) -> Rollout:
    return Rollout(setting, "instr", seed, seed, True, steps, np.full((steps + 1, 32), seed, np.float32),
                   np.zeros((steps, 4), np.float32), np.zeros(steps, np.int8), ("",) * steps, ())


def result(name: str, successes: int, episodes: int) -> SettingResult:
    return SettingResult(setting=name, successes=successes, episodes=episodes)


def test_only_measured_mastered_settings_outside_the_boundary_are_rehearsed():
    cfg = loop_config("smoke", {"collect.rehearse": 4})
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    a, b, c = ss[0].name, ss[1].name, ss[2].name
    before = [result(a, 8, 10), result(b, 9, 10), result(c, 7, 10)]  # ss[3:] not measured this round
    assert [s.name for s in rehearse.mastered(before, ss, [b], cfg)] == [a]  # b: boundary; c: below 0.8
    assert rehearse.mastered(before, ss, [], loop_config("smoke")) == []  # off by default
    assert [s.name for s in rehearse.mastered(before, ss, [], cfg)] == [a, b]


def test_rehearsal_needs_a_strategy_that_keeps_successes():
    with pytest.raises(ValueError, match="collect.rehearse.*strategy=.advantage."):
        loop_config("default", {"collect.rehearse": 8, "collect.strategy": "advantage", "collect.hindsight": 0})
    with pytest.raises(ValueError, match="rehearse"):
        loop_config("default", {"collect.rehearse": 257})


def test_nothing_rehearsed_leaves_the_dataset_as_it_was(tmp_path):
    ds = Dataset(str(workers.save_rollouts([roll("a", 1)], tmp_path / "now.npz")), "d", 1, 3)
    out = rehearse.mix(ds, [], tmp_path / "mixed.npz", 10)
    assert out.dataset is ds and out.per_setting == {} and not (tmp_path / "mixed.npz").exists()


def test_a_round_trains_on_its_boundary_then_the_mastered_settings_successes(tmp_path):
    """run_round on a fake executor: the mastered setting is rehearsed with `rehearse` single attempts
    on the round's collection block, every success kept; the adapter trains on boundary + rehearsal."""
    cfg = loop_config("smoke", {"collect.rehearse": 3, "secl.tau_low": 0.2, "secl.tau_high": 0.8})
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    good = ss[0].name
    jobs, trained_on = [], []

    class Ex:
        def submit(self, kind, **args):
            s, f = args["setting"], Future()
            if kind == "collect":
                jobs.append((s.name, args["cfg"], args["seed_offset"]))
                rolls = [roll(s.name, args["seed_offset"] + i) for i in range(args["cfg"].starts)]
                f.set_result(CollectStats(setting=s.name, strategy=args["cfg"].strategy, starts=len(rolls),
                                          attempts=1, successes=len(rolls), kept=len(rolls),
                                          varying_start_fraction=None, always_success_starts=len(rolls),
                                          never_success_starts=0, seconds=0.0, rollouts=rolls))
            else:
                n = args["episodes"]
                k = n if s.name == good else n // 2  # `good` mastered, the others inside the band
                f.set_result(SettingResult(setting=s.name, successes=k, episodes=n, outcomes=[
                    Episode(seed=args["seed_offset"] + i, success=i < k, steps=5) for i in range(n)]))
            return f

        def train(self, model, dataset_path, dataset_digest, *rest):
            trained_on.append(dataset_path)
            raise KeyboardInterrupt  # stop the round here: the training set is what this test is about

    with pytest.raises(KeyboardInterrupt):
        run_round(cfg, ss, Model("ck", "d"), 2, tmp_path / "work", Ex())
    block = seeds.collection_offset(cfg.replicate, 2, 0)
    rehearsal = [(name, c) for name, c, off in jobs if name == good]
    assert len(rehearsal) == 1 and all(off == block for _, _, off in jobs)
    (_, c), = rehearsal
    assert (c.strategy, c.starts, c.attempts, c.hindsight, c.budget) == ("successes", 3, 1, 0, 3)
    boundary = [name for name, _, _ in jobs if name != good]
    assert boundary and good not in boundary
    (path,) = trained_on
    got = workers.load_rollouts(path)
    assert [r.setting for r in got[-3:]] == [good] * 3  # the boundary's rollouts first, then the rehearsal's
    assert {r.setting for r in got[:-3]} == set(boundary)
