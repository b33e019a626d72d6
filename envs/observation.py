"""One fixed-size state vector for every family, so one multi-task policy serves all settings.

Layout of the STATE_DIM = 32 vector (positions in metres, world frame, robot base at x=-0.615):

======  ==================================================================================
index   content
======  ==================================================================================
0:3     TCP position
3       gripper opening, normalised to [0, 1] (0 closed, 1 fully open)
4:7     primary object position (the cube to move: PickCube/Push/Pull cube, Stack cube A)
7:10    primary object minus TCP
10:13   target position: where the primary object's centre must end up
        (pick: goal site; push/pull: goal region centre at cube-centre height;
        stack: the place-on point, one cube size above cube B)
13:16   target minus primary object (about 0 on success)
16      is-grasped (1.0 while the gripper holds the primary object)
17:20   secondary object minus TCP (stack: cube B; pick/push/pull: the distractor), 0 if none
20:29   robot joint positions (9: 7 arm joints, 2 fingers)
29      cube half size
30      goal tolerance (pick: goal_thresh; push/pull: goal_radius; stack: the xy tolerance
        of StackCube's success test, |half-diagonal| + 5 mm)
31      1.0 if a secondary object exists, else 0.0
======  ==================================================================================

Everything is computed from the true simulator state as batched torch float32 (num_envs, 32).
It works for the SECL variants and for the built-in tasks (they share attribute names).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch

from envs.families import INSTRUCTIONS, Family

__all__ = ["GRASP_INFO", "INSTRUCTIONS", "LAYOUT", "STATE_DIM", "TaskState", "observe", "state_vector", "task_state"]

STATE_DIM = 32
LAYOUT: dict[str, slice] = {
    "tcp_pos": slice(0, 3),
    "gripper_opening": slice(3, 4),
    "object_pos": slice(4, 7),
    "object_minus_tcp": slice(7, 10),
    "target_pos": slice(10, 13),
    "target_minus_object": slice(13, 16),
    "is_grasped": slice(16, 17),
    "secondary_minus_tcp": slice(17, 20),
    "qpos": slice(20, 29),
    "cube_half_size": slice(29, 30),
    "goal_tolerance": slice(30, 31),
    "has_secondary": slice(31, 32),
}
"""Name -> slice of the state vector (the table above)."""
STACK_XY_SLACK = 0.005
"""StackCube's success test accepts cube A within |half-diagonal| + 5 mm of cube B in xy."""


@dataclass(frozen=True)
class TaskState:
    """The true task state of a batch of envs: what the observation and the experts read."""

    tcp_pos: torch.Tensor  # (N, 3)
    gripper_opening: torch.Tensor  # (N,) in [0, 1]
    object_pos: torch.Tensor  # (N, 3)
    target_pos: torch.Tensor  # (N, 3)
    is_grasped: torch.Tensor  # (N,) bool
    secondary_pos: torch.Tensor | None  # (N, 3) or None
    qpos: torch.Tensor  # (N, 9)
    cube_half_size: float
    goal_tolerance: float


GRASP_INFO: dict[str, str] = {"pick_cube": "is_grasped", "stack_cube": "is_cubeA_grasped"}
"""The `info` key under which a family's `evaluate()` already reports the is-grasped flag of its
primary object (the same `agent.is_grasping` query `task_state` would make)."""


def task_state(env, family: Family, is_grasped: torch.Tensor | None = None) -> TaskState:
    """Read the task state of `env` (any wrapper of a ManiSkill env of `family`); `is_grasped`,
    when given, is used instead of a contact query."""
    base = env.unwrapped
    agent = base.agent
    if family == "pick_cube":
        obj, secondary = base.cube, getattr(base, "distractor", None)
        half, tol = float(base.cube_half_size), float(base.goal_thresh)
        target = base.goal_site.pose.p
    elif family in ("push_cube", "pull_cube"):
        obj, secondary = base.obj, getattr(base, "distractor", None)
        half, tol = float(base.cube_half_size), float(base.goal_radius)
        target = base.goal_region.pose.p.clone()
        target[:, 2] = half
    elif family == "stack_cube":
        obj, secondary = base.cubeA, base.cubeB
        half = float(base.cube_half_size[2])
        tol = float(torch.linalg.norm(base.cube_half_size[:2])) + STACK_XY_SLACK
        target = secondary.pose.p + torch.tensor([0.0, 0.0, 2 * half], device=base.device)
    else:
        raise ValueError(f"family must be one of {list(INSTRUCTIONS)}, got {family!r}")
    qpos = agent.robot.get_qpos()
    finger_max = agent.robot.get_qlimits()[0, -2:, 1].sum()
    return TaskState(
        tcp_pos=agent.tcp.pose.p,
        gripper_opening=(qpos[:, -2:].sum(-1) / finger_max).clamp(0.0, 1.0),
        object_pos=obj.pose.p,
        target_pos=target,
        is_grasped=agent.is_grasping(obj) if is_grasped is None else is_grasped,
        secondary_pos=None if secondary is None else secondary.pose.p,
        qpos=qpos,
        cube_half_size=half,
        goal_tolerance=tol,
    )


def state_vector(state: TaskState) -> torch.Tensor:
    """Flatten a TaskState into the (N, STATE_DIM) float32 layout documented above."""
    n = state.tcp_pos.shape[0]
    dev = state.tcp_pos.device
    col = lambda v: torch.full((n, 1), float(v), device=dev)  # noqa: E731
    if state.secondary_pos is None:
        secondary, has_secondary = torch.zeros((n, 3), device=dev), col(0.0)
    else:
        secondary, has_secondary = state.secondary_pos - state.tcp_pos, col(1.0)
    parts = [
        state.tcp_pos,
        state.gripper_opening[:, None],
        state.object_pos,
        state.object_pos - state.tcp_pos,
        state.target_pos,
        state.target_pos - state.object_pos,
        state.is_grasped[:, None].float(),
        secondary,
        state.qpos,
        col(state.cube_half_size),
        col(state.goal_tolerance),
        has_secondary,
    ]
    vec = torch.cat([p.to(device=dev, dtype=torch.float32) for p in parts], dim=1)
    assert vec.shape[1] == STATE_DIM, f"state vector has {vec.shape[1]} columns, expected {STATE_DIM}"
    return vec


def observe(env, family: Family, is_grasped: torch.Tensor | None = None) -> torch.Tensor:
    """The (num_envs, 32) state vector of `env` (`is_grasped`: see `task_state`)."""
    return state_vector(task_state(env, family, is_grasped))
