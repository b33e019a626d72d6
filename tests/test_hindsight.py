"""Hindsight relabelling of failed rollouts (`collect.hindsight`; no simulator)."""
from __future__ import annotations

import numpy as np
import pytest
from pydantic import ValidationError

from envs.observation import LAYOUT
from envs.thoughts import INITIAL, NORMAL
from sentinel.config import CollectConfig
from sentinel.hindsight import relabel
from sentinel.rollout import Rollout
from sentinel.workers import hindsight_rollouts, load_rollouts, save_rollouts


def failed(path: np.ndarray, grasped: bool = True, half: float = 0.02, tol: float = 0.01, seed: int = 0) -> Rollout:
    """A failed rollout whose cube follows `path` ((T + 1, 3)), the goal far from where it ends."""
    T = len(path) - 1
    obs = np.zeros((T + 1, 32), np.float32)
    obs[:, LAYOUT["object_pos"]] = path
    obs[:, LAYOUT["target_pos"]] = [0.3, 0.3, 0.3]
    obs[:, LAYOUT["target_minus_object"]] = obs[:, LAYOUT["target_pos"]] - path
    obs[-1, LAYOUT["is_grasped"]] = float(grasped)
    obs[:, LAYOUT["cube_half_size"]] = half
    obs[:, LAYOUT["goal_tolerance"]] = tol
    status = np.array([INITIAL] + [NORMAL] * (T - 1), np.int8)
    return Rollout("s", "pick up the red cube and move it to the goal", seed, seed, False, T, obs,
                   np.arange(T * 4, dtype=np.float32).reshape(T, 4), status, tuple(f"m{t}" for t in range(T)), ())


def lift_then_hold(T: int = 20, hold_from: int = 12) -> np.ndarray:
    """The cube rises from the table to 0.15 m and stays there from step `hold_from`."""
    z = np.minimum(np.arange(T + 1) / hold_from, 1.0) * 0.13 + 0.02
    return np.stack([np.full(T + 1, 0.05), np.zeros(T + 1), z], 1)


def test_a_lifted_failure_becomes_a_success_for_where_it_held_the_cube_cut_where_it_got_there():
    r = relabel(failed(lift_then_hold()), "pick_cube")
    assert r is not None and r.success and r.relabelled
    assert r.steps == 12 and r.obs.shape == (13, 32) and r.actions.shape == (12, 4)   # cut at the first arrival
    assert len(r.status) == 12 and r.step_memory == tuple(f"m{t}" for t in range(12))
    goal = np.array([0.05, 0.0, 0.15], np.float32)
    np.testing.assert_allclose(r.obs[:, LAYOUT["target_pos"]], np.broadcast_to(goal, (13, 3)), atol=1e-6)
    np.testing.assert_allclose(r.obs[:, LAYOUT["target_minus_object"]], goal - r.obs[:, LAYOUT["object_pos"]],
                               atol=1e-6)
    np.testing.assert_array_equal(r.actions, np.arange(48, dtype=np.float32).reshape(12, 4))
    other = [s for s in range(32) if s not in range(10, 16)]
    np.testing.assert_array_equal(r.obs[:, other], failed(lift_then_hold()).obs[:13, other])


def test_failures_that_did_not_move_the_cube_are_not_relabelled():
    assert relabel(failed(lift_then_hold(), grasped=False), "pick_cube") is None          # dropped it
    on_table = np.tile([0.05, 0.0, 0.02], (21, 1))
    assert relabel(failed(on_table), "pick_cube") is None                                  # never lifted
    assert relabel(failed(on_table), "push_cube") is None                                  # never pushed
    assert relabel(failed(lift_then_hold()), "stack_cube") is None                          # no goal to move
    pushed = np.stack([np.linspace(0.0, 0.12, 21), np.zeros(21), np.full(21, 0.02)], 1)
    r = relabel(failed(pushed, tol=0.1), "push_cube")
    assert r is not None and r.steps < 20                      # within half the 0.1 radius of the end early
    with pytest.raises(ValueError, match="already succeeded"):
        ok = failed(lift_then_hold())
        ok.success = True
        relabel(ok, "pick_cube")


def test_hindsight_keeps_at_most_its_budget_spread_over_starts_and_is_saved(tmp_path):
    rolls = [failed(lift_then_hold(), seed=s) for s in range(12)]          # 3 starts x 4 attempts, all failed
    cfg = CollectConfig(starts=3, attempts=4, hindsight=3)
    out = hindsight_rollouts(rolls, "pick_cube", cfg)
    assert [r.env_seed for r in out] == [0, 4, 8]                           # attempt 0 of every start first
    back = load_rollouts(save_rollouts(out, tmp_path / "d.npz"))
    assert all(r.relabelled and r.success for r in back) and back[0].steps == 12
    np.testing.assert_array_equal(back[0].obs, out[0].obs)


def test_hindsight_needs_the_policys_own_successes_strategy():
    with pytest.raises(ValidationError, match="collect.hindsight"):
        CollectConfig(strategy="advantage", hindsight=4)
    with pytest.raises(ValidationError, match="collect.hindsight"):
        CollectConfig(strategy="expert", hindsight=4)


def test_relabelled_goal_fields_keep_the_observation_noise_of_the_episode():
    """In an observation-noise setting every state entry carries i.i.d. noise; a relabelled goal
    must carry the same noise, not read as a noise-free constant."""
    rng = np.random.default_rng(0)
    clean = failed(lift_then_hold())
    noisy_obs = clean.obs.copy()
    noise = rng.normal(0, 0.005, noisy_obs[:, 10:16].shape).astype(np.float32)
    noisy_obs[:, 10:16] += noise
    r = relabel(Rollout(**{**clean.__dict__, "obs": noisy_obs}), "pick_cube")
    assert r is not None
    tgt, rel = LAYOUT["target_pos"], LAYOUT["target_minus_object"]
    goal = np.array([0.05, 0.0, 0.15], np.float32)
    shift = goal - np.median(noisy_obs[:, tgt], axis=0)
    np.testing.assert_allclose(r.obs[:, tgt] - noisy_obs[:13, tgt], np.broadcast_to(shift, (13, 3)), atol=1e-6)
    assert r.obs[:, tgt].std(0).min() > 0.002          # still noisy, like the real goal readings
    true_rel = goal - clean.obs[:13, LAYOUT["object_pos"]]
    err = 0.3 - np.median(noisy_obs[:, tgt], axis=0)  # the median's error on the episode's own goal (0.3)
    np.testing.assert_allclose(r.obs[:, rel] - true_rel, noise[:13, 3:6] + err, atol=1e-5)  # the step's noise


class StepTask:
    """A fake `hindsight.Task`: a recorded state is [step]; the task succeeds from step `from_step`
    on at the goal the cube reached, never elsewhere; goals with x > `x_max` lie outside the support."""

    def __init__(self, roll: Rollout, from_step: int, x_max: float = 1.0):
        self.reached, self.from_step, self.x_max = roll.obs[-1, LAYOUT["object_pos"]], from_step, x_max
        self.checked: list[int] = []

    def inside(self, goal):
        return goal[0] <= self.x_max

    def success(self, state, goal):
        self.checked.append(int(state[0]))
        return int(state[0]) >= self.from_step and np.linalg.norm(goal - self.reached) < 1e-6


def with_states(r: Rollout) -> Rollout:
    return Rollout(**{**r.__dict__, "states": np.arange(r.steps + 1, dtype=np.float32)[:, None]})


def test_the_tasks_own_check_decides_the_cut_and_a_goal_it_never_confirms_is_dropped():
    roll = with_states(failed(lift_then_hold()))
    r = relabel(roll, "pick_cube", StepTask(roll, from_step=15))     # e.g. the robot is static only from step 15
    assert r is not None and r.steps == 15 and r.obs.shape == (16, 32) and r.states is None
    assert relabel(roll, "pick_cube", StepTask(roll, from_step=99)) is None      # never a success there
    task = StepTask(roll, from_step=2)
    assert relabel(roll, "pick_cube", task).steps == 4 and min(task.checked) == 4  # no cut below min_steps
    with pytest.raises(ValueError, match="simulator states"):
        relabel(failed(lift_then_hold()), "pick_cube", task)


def test_a_goal_outside_the_settings_support_is_relabelled_only_when_support_is_off():
    roll = with_states(failed(lift_then_hold()))                  # ends at x = 0.05
    task = StepTask(roll, from_step=12, x_max=0.0)
    assert relabel(roll, "pick_cube", task) is None
    assert relabel(roll, "pick_cube", task, support=False).steps == 12


def test_the_placebo_keeps_count_and_cuts_but_labels_each_with_a_goal_it_did_not_reach():
    paths = [lift_then_hold() + np.array([0.03 * s, 0.0, 0.0]) for s in range(4)]
    rolls = [with_states(failed(p, seed=s)) for s, p in enumerate(paths)]
    cfg = CollectConfig(starts=4, attempts=1, hindsight=4)
    real = hindsight_rollouts(rolls, "pick_cube", cfg)
    fake = hindsight_rollouts(rolls, "pick_cube", cfg.model_copy(update={"hindsight_placebo": True}))
    assert len(fake) == len(real) == 4
    tgt = LAYOUT["target_pos"]
    for r, f in zip(real, fake):
        assert (f.env_seed, f.steps, f.relabelled, f.success) == (r.env_seed, r.steps, True, True)
        np.testing.assert_array_equal(f.actions, r.actions)
        assert np.linalg.norm(f.obs[-1, tgt] - f.obs[-1, LAYOUT["object_pos"]]) > 0.01   # not where it ended
    assert sorted(map(tuple, (f.obs[0, tgt].round(4) for f in fake))) == \
        sorted(map(tuple, (r.obs[0, tgt].round(4) for r in real)))                      # the same goals, permuted


def test_the_placebo_needs_relabelling_on():
    with pytest.raises(ValidationError, match="hindsight_placebo"):
        CollectConfig(hindsight=0, hindsight_placebo=True)
