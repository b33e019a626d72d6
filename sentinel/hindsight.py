"""Hindsight relabelling of failed rollouts (HER, Andrychowicz et al. 2017) for SECL collection.

A failed attempt still shows how to reach the place where the policy left the cube. Relabelled
with that place as its goal, and cut at the first step from which the cube stays there, it is a
successful episode of the same task for another goal: the policy's own experience, failures
included, without a critic. The goal sits in the state vector (`envs.observation.LAYOUT`:
`target_pos`, `target_minus_object`), so relabelling moves those two fields at every step by the
same shift, the new goal minus the episode's own (the median of its readings: constant without
noise). Each step's observation noise on them (`observation_noise` settings add i.i.d. noise to
every entry) is kept, so a relabelled row reads like a real one. Statuses and thought memories stay
what the policy produced.

Which failures qualify, per family:
- pick_cube: the cube is held and lifted clear of the table at the last step (a goal in the air,
  as PickCube samples them);
- push_cube / pull_cube: the cube was moved at least `min_move` in the plane and still lies on
  the table;
- stack_cube: never (its target is a place on the other cube, which did not move).

The cut point is the first step from which the cube stays within `inside` x the setting's goal
tolerance (read from the state vector) of the new goal, so a relabelled episode ends, like a real
success, when the task is first achieved; it needs at least `min_steps` steps.
"""
from __future__ import annotations

import dataclasses

import numpy as np

from envs.observation import LAYOUT

OBJ, TARGET, TARGET_REL = LAYOUT["object_pos"], LAYOUT["target_pos"], LAYOUT["target_minus_object"]
GRASPED, HALF, TOL = LAYOUT["is_grasped"].start, LAYOUT["cube_half_size"].start, LAYOUT["goal_tolerance"].start


def relabel(roll, family: str, *, inside: float = 0.5, min_move: float = 0.05, lift: float = 0.02,
            min_steps: int = 4):
    """`roll` (a failed `sentinel.rollout.Rollout`) relabelled as a success for the goal it
    reached, or None when it does not qualify (see the module docstring)."""
    if roll.success:
        raise ValueError("hindsight.relabel: the rollout already succeeded; only failures are relabelled")
    if family not in ("pick_cube", "push_cube", "pull_cube"):
        return None
    obs = np.asarray(roll.obs, np.float32)
    obj = obs[:, OBJ]
    half, tol = float(np.median(obs[:, HALF])), float(np.median(obs[:, TOL]))
    goal = obj[-1].copy()
    if family == "pick_cube":
        if obs[-1, GRASPED] < 0.5 or goal[2] < half + lift:
            return None
        dist = np.linalg.norm(obj - goal, axis=1)
    else:
        if np.linalg.norm(obj[-1, :2] - obj[0, :2]) < min_move or abs(goal[2] - half) > 0.01:
            return None
        dist = np.linalg.norm(obj[:, :2] - goal[:2], axis=1)
    outside = np.flatnonzero(dist > inside * tol)
    t = int(outside[-1]) + 1 if len(outside) else 0  # first step from which the cube stays at the goal
    if t < min_steps:
        return None
    new = obs[: t + 1].copy()
    shift = goal - np.median(obs[:, TARGET], axis=0)  # the goal is constant within an episode
    new[:, TARGET] += shift
    new[:, TARGET_REL] += shift
    cut = lambda x: None if x is None else x[:t]  # noqa: E731
    return dataclasses.replace(
        roll, success=True, steps=t, obs=new, actions=np.asarray(roll.actions)[:t], status=cut(roll.status),
        step_memory=tuple(roll.step_memory[:t]), action_mask=cut(roll.action_mask), advantage=None,
        relabelled=True)
