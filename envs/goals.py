"""A setting's goal as the task defines it: where goals can lie, moving the goal, and the task's
own success check at a recorded state, for hindsight relabelling (`sentinel.hindsight`).

Goals are points in the state vector's convention (`envs.observation`, `target_pos`): PickCube's
goal site; Push/PullCube's goal region centre at cube-centre height. StackCube has none to move
(its target is a place on cube B).

- `goal_support`: the box the setting samples goals from (the marginal over starts). PickCube draws
  the goal's xy over the spawn square and its height in [half, half + max_goal_height]; Push/Pull
  place it `direction * (0.1 + goal_radius)` along x from the cube's start, so its support is the
  spawn square shifted by that offset (given the start the goal is a single point: a relabelled
  goal inside the support is one the setting could have asked for, from some start).
- `success_at`: restores a recorded `env.get_state()` (robot joints and velocities, every actor's
  pose and velocity), moves the goal actor and calls the task's `evaluate()`: every term of its
  success (PickCube: placed within `goal_thresh` and the robot static; PushCube: within the
  radius and on the table; PullCube: within the radius).
"""
from __future__ import annotations

import numpy as np
import torch
from mani_skill.utils.structs import Pose

from envs.families import Family
from envs.observation import task_state

__all__ = ["MOVABLE", "goal_support", "inside_support", "set_goal", "success_at", "task_goal"]

MOVABLE: tuple[Family, ...] = ("pick_cube", "push_cube", "pull_cube")
"""Families whose goal is a point a relabelled episode can move."""
_DIRECTION = {"push_cube": 1.0, "pull_cube": -1.0}


def _check(family: str) -> None:
    if family not in MOVABLE:
        raise ValueError(f"family must be one of {list(MOVABLE)} (a goal that can be moved), got {family!r}")


def goal_support(env, family: Family) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) corners (3,) of the box the setting's goals are drawn from (module docstring)."""
    _check(family)
    base = env.unwrapped
    half = float(base.cube_half_size)
    if family == "pick_cube":
        s, c = float(base.cube_spawn_half_size), np.asarray(base.cube_spawn_center, np.float64)
        lo = np.array([c[0] - s, c[1] - s, half])
        hi = np.array([c[0] + s, c[1] + s, half + float(base.max_goal_height)])
        return lo, hi
    s = float(getattr(base, "spawn_half_size", 0.1))
    dx = float(getattr(base, "goal_direction", _DIRECTION[family])) * (0.1 + float(base.goal_radius))
    return np.array([dx - s, -s, half]), np.array([dx + s, s, half])


def inside_support(env, family: Family, goal: np.ndarray, slack: float = 1e-6) -> bool:
    """Whether `goal` lies in `goal_support` (Push/Pull: its xy; the height is the cube's own)."""
    lo, hi = goal_support(env, family)
    g = np.asarray(goal, np.float64)
    dims = slice(0, 3) if family == "pick_cube" else slice(0, 2)
    return bool(np.all(g[dims] >= lo[dims] - slack) and np.all(g[dims] <= hi[dims] + slack))


def task_goal(env, family: Family) -> np.ndarray:
    """The current episode's goal (3,), noise-free, as the state vector places it."""
    _check(family)
    return task_state(env, family, is_grasped=torch.zeros(1, dtype=torch.bool)).target_pos[0].cpu().numpy()


def set_goal(env, family: Family, goal: np.ndarray) -> None:
    """Move the task's goal actor to `goal` (state-vector convention; Push/Pull keep the region's
    own height and orientation)."""
    _check(family)
    base = env.unwrapped
    p = torch.as_tensor(np.asarray(goal, np.float32), device=base.device).reshape(1, 3)
    if family == "pick_cube":
        base.goal_site.set_pose(Pose.create_from_pq(p=p))
        return
    region = base.goal_region.pose
    p = p.clone()
    p[:, 2] = region.p[:, 2]
    base.goal_region.set_pose(Pose.create_from_pq(p=p, q=region.q))


def success_at(env, family: Family, state: np.ndarray, goal: np.ndarray) -> bool:
    """The task's own success at a recorded state (`env.unwrapped.get_state()`, (D,)) with the goal
    moved to `goal`: ManiSkill's `set_state`, `set_goal`, then `evaluate()['success']`. A CPU env
    (num_envs 1) of the same setting; it is left in that state (reset it before its next episode)."""
    base = env.unwrapped
    base.set_state(torch.as_tensor(np.asarray(state, np.float32), device=base.device).reshape(1, -1))
    set_goal(env, family, goal)
    return bool(torch.as_tensor(base.evaluate()["success"]).reshape(-1)[0])
