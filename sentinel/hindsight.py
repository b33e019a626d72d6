"""Hindsight relabelling of failed rollouts (HER, Andrychowicz et al. 2017) for SECL collection.

A failed attempt still shows how to reach the place where the policy left the cube. Relabelled
with that place as its goal, and cut at the first step at which the task counts it a success
there, it is a successful episode of the same task for another goal: the policy's own experience,
failures included, without a critic. The goal sits in the state vector (`envs.observation.LAYOUT`:
`target_pos`, `target_minus_object`), so relabelling moves those two fields at every step by the
same shift, the new goal minus the episode's own (the median of its readings: constant without
noise). Each step's observation noise on them (`observation_noise` settings add i.i.d. noise to
every entry) is kept, so a relabelled row reads like a real one. Statuses and thought memories stay
what the policy produced.

Which failures are proposed (`propose`, from the recorded observations), per family:
- pick_cube: the cube is held and lifted clear of the table at the last step (a goal in the air,
  as PickCube samples them);
- push_cube / pull_cube: the cube was moved at least `min_move` in the plane and still lies on
  the table;
- stack_cube: never (its target is a place on the other cube, which did not move);
and the cube must stay within `inside` x the goal tolerance of where it ended from some step on.

Which proposals are kept (`relabel`, with a `Task`: the environment's own check,
`envs.goals`): the new goal lies in the setting's goal support (unless `support=False`), and the
task's success function, evaluated at the recorded simulator state with the goal moved there,
holds at some step; the episode is cut at the first such step (at least `min_steps`), as a real
episode ends when the task is first achieved. PickCube's check includes its static-robot term.

The placebo (`placebo`, a control; `collect.hindsight_placebo`): the same kept episodes, cut at the same steps, but each
labelled with another kept episode's goal, one the task confirms it did NOT reach at the cut: the
same count, lengths and goal distribution, with the goal unrelated to what the actions did.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from envs.observation import LAYOUT

OBJ, TARGET, TARGET_REL = LAYOUT["object_pos"], LAYOUT["target_pos"], LAYOUT["target_minus_object"]
GRASPED, HALF, TOL = LAYOUT["is_grasped"].start, LAYOUT["cube_half_size"].start, LAYOUT["goal_tolerance"].start
FAMILIES = ("pick_cube", "push_cube", "pull_cube")


class Task(Protocol):
    """The environment's view of a goal (`sentinel.workers.SimTask` over `envs.goals`)."""

    def inside(self, goal: np.ndarray) -> bool:
        """Whether the setting could have drawn `goal`."""

    def success(self, state: np.ndarray, goal: np.ndarray) -> bool:
        """The task's success at a recorded simulator state, with the goal at `goal`."""


@dataclass(frozen=True)
class Proposal:
    goal: np.ndarray  # (3,) where the cube ended
    arrive: int  # first step from which the cube stays within `inside` x tolerance of it


def propose(roll, family: str, *, inside: float = 0.5, min_move: float = 0.05,
            lift: float = 0.02) -> Proposal | None:
    """The goal a failed rollout reached, from its observations, or None (module docstring)."""
    if roll.success:
        raise ValueError("hindsight: the rollout already succeeded; only failures are relabelled")
    if family not in FAMILIES:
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
    return Proposal(goal, int(outside[-1]) + 1 if len(outside) else 0)


def relabelled(roll, goal: np.ndarray, t: int):
    """`roll` cut after `t` steps, as a success for `goal`: the goal fields of every kept
    observation shifted by `goal` minus the episode's own goal."""
    obs = np.asarray(roll.obs, np.float32)
    new = obs[: t + 1].copy()
    shift = np.asarray(goal, np.float32) - np.median(obs[:, TARGET], axis=0)  # the goal is constant in an episode
    new[:, TARGET] += shift
    new[:, TARGET_REL] += shift
    cut = lambda x: None if x is None else x[:t]  # noqa: E731
    return dataclasses.replace(
        roll, success=True, steps=t, obs=new, actions=np.asarray(roll.actions)[:t], status=cut(roll.status),
        step_memory=tuple(roll.step_memory[:t]), action_mask=cut(roll.action_mask), advantage=None,
        relabelled=True, states=None)


def first_success(roll, goal: np.ndarray, task: Task, min_steps: int) -> int | None:
    """The first step (>= min_steps) whose recorded state the task counts a success at `goal`."""
    if roll.states is None or len(roll.states) != roll.steps + 1:
        raise ValueError("hindsight: confirming a relabelled goal needs the rollout's simulator states "
                         "(run_episodes(..., states=True))")
    return next((t for t in range(min_steps, roll.steps + 1) if task.success(roll.states[t], goal)), None)


def relabel(roll, family: str, task: Task | None = None, *, support: bool = True, inside: float = 0.5,
            min_move: float = 0.05, lift: float = 0.02, min_steps: int = 4):
    """`roll` (a failed `sentinel.rollout.Rollout`) relabelled as a success for the goal it
    reached, or None when it does not qualify. With `task`, the goal must lie in the setting's
    support (`support`) and the task's success function decides the cut; without one (tests of the
    proposal only), the cut is where the cube arrived."""
    p = propose(roll, family, inside=inside, min_move=min_move, lift=lift)
    if p is None:
        return None
    if task is None:
        t = p.arrive if p.arrive >= min_steps else None
    elif support and not task.inside(p.goal):
        return None
    else:
        t = first_success(roll, p.goal, task, min_steps)
    return None if t is None else relabelled(roll, p.goal, t)


def placebo(kept: list, rolls: list, task: Task | None) -> list:
    """The placebo of relabelled rollouts `kept` (each cut from one of the failures `rolls`, by env
    seed and sampler seed): the same cut, labelled with the goal of another kept rollout (the next
    one that the task confirms was NOT reached at the cut), else with another rollout's own
    commanded goal; one with no such goal is dropped."""
    src = {(r.env_seed, r.sampler_seed): r for r in rolls}
    goals = [np.median(k.obs[:, TARGET], axis=0) for k in kept]  # the relabelled goals (noise median)
    commanded = [np.median(np.asarray(r.obs)[:, TARGET], axis=0) for r in rolls]
    out = []
    for i, k in enumerate(kept):
        orig = src[(k.env_seed, k.sampler_seed)]
        others = [goals[(i + j) % len(kept)] for j in range(1, len(kept))] + \
                 [g for r, g in zip(rolls, commanded) if r is not orig]
        for g in others:
            far = np.linalg.norm(k.obs[-1, OBJ] - g) > float(np.median(k.obs[:, TOL]))
            if far and (task is None or not task.success(orig.states[k.steps], g)):
                out.append(relabelled(orig, g, k.steps))
                break
    return out
