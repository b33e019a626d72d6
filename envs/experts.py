"""Scripted waypoint experts for `pd_ee_delta_pos`, one per family, from true object poses.

At `reset(env)` an expert plans an explicit list of `Waypoint`s (TCP target, gripper state,
subtask name) from the simulator state; `act(env)` then tracks the current waypoint with a
proportional controller and advances when the TCP is within the waypoint's tolerance and
has stayed there `hold_steps` steps. The plan is public and mutable between `reset` and the
first `act`, so error injection can edit it (drop a gripper change, perturb a position,
shift a target toward the distractor)::

    expert = make_expert("pick_cube")
    obs, info = env.reset(seed=0)
    expert.reset(env)
    expert.waypoints[2] = dataclasses.replace(expert.waypoints[2], gripper="open")
    while not done:
        obs, reward, terminated, truncated, info = env.step(expert.act(env))

Plans (h = cube half size, c / a / b = cube / cube A / cube B centre, g = target):

* pick_cube:  reach above cube -> descend -> grasp (close, hold) -> carry to goal
* push_cube:  reach behind cube -> lower -> push to goal      (gripper closed throughout)
* pull_cube:  reach beyond cube -> lower -> pull to goal      (gripper closed throughout)
* stack_cube: reach above cube A -> descend -> grasp -> lift -> move above cube B
              -> lower onto cube B -> release (open, hold) -> retreat
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import torch

from envs.families import Family
from envs.observation import TaskState, task_state

__all__ = ["Expert", "GRIPPER_ACTION", "Waypoint", "make_expert", "plan_waypoints"]

Gripper = Literal["open", "closed"]
GRIPPER_ACTION: dict[Gripper, float] = {"open": 1.0, "closed": -1.0}
"""pd_ee_delta_pos gripper command of each gripper state."""
ACTION_SCALE = 0.1
"""Metres of TCP target offset per unit action (Panda's pd_ee_delta_pos bounds are +-0.1 m)."""

HOVER = 0.05
"""Height (m) above an object's centre at which the gripper approaches it."""
GRASP_HOLD = 4
"""Steps to keep still while the gripper closes (it closes fully in about 3 control steps)."""
RELEASE_HOLD = 3
PUSH_GAP = 0.03
"""Clearance (m) between the closed fingers and the cube's face before pushing/pulling."""
FINGER_HALF_THICKNESS = 0.01
"""Half the x-extent (m) of the closed fingers: the TCP stops this far behind the cube face."""
MIN_TCP_HEIGHT = 0.015
"""Lowest TCP height (m) the experts command, so the fingertips stay clear of the table."""


@dataclass(frozen=True)
class Waypoint:
    """One step of a plan: move the TCP to `position` with the gripper `gripper`."""

    position: tuple[float, float, float]
    gripper: Gripper
    subtask: str
    tolerance: float = 0.01
    hold_steps: int = 0


def _p(x: torch.Tensor, dz: float = 0.0) -> tuple[float, float, float]:
    return (float(x[0]), float(x[1]), float(x[2]) + dz)


def _plan_pick(s: TaskState) -> list[Waypoint]:
    c, g = s.object_pos[0], s.target_pos[0]
    grasp_dz = max(float(c[2]), MIN_TCP_HEIGHT) - float(c[2])
    return [
        Waypoint(_p(c, HOVER), "open", "reach above cube", tolerance=0.02),
        Waypoint(_p(c, grasp_dz), "open", "descend", tolerance=0.008),
        Waypoint(_p(c, grasp_dz), "closed", "grasp", tolerance=0.02, hold_steps=GRASP_HOLD),
        Waypoint(_p(g), "closed", "carry to goal", tolerance=0.005),
    ]


def _plan_slide(verb: str, side: str) -> Callable[[TaskState], list[Waypoint]]:
    """Push and pull share one plan: start on the far side of the cube from the goal, slide it in."""

    def plan(s: TaskState) -> list[Waypoint]:
        c, g, h = s.object_pos[0], s.target_pos[0], s.cube_half_size
        d = 1.0 if float(g[0]) >= float(c[0]) else -1.0  # direction of travel along x
        z = max(h, MIN_TCP_HEIGHT)
        start = (float(c[0]) - d * (h + PUSH_GAP + FINGER_HALF_THICKNESS), float(c[1]), z)
        end = (float(g[0]) - d * (h + FINGER_HALF_THICKNESS), float(c[1]), z)
        return [
            Waypoint((start[0], start[1], float(c[2]) + h + HOVER), "closed", f"reach {side} cube", tolerance=0.02),
            Waypoint(start, "closed", "lower", tolerance=0.01),
            Waypoint(end, "closed", f"{verb} to goal", tolerance=0.01),
        ]

    return plan


def _plan_stack(s: TaskState) -> list[Waypoint]:
    a, h = s.object_pos[0], s.cube_half_size
    place = s.target_pos[0]  # cube A's centre when resting on cube B
    grasp_dz = max(float(a[2]), MIN_TCP_HEIGHT) - float(a[2])
    carry_z = float(place[2]) + 2 * h + 0.02
    return [
        Waypoint(_p(a, HOVER), "open", "reach above cube A", tolerance=0.02),
        Waypoint(_p(a, grasp_dz), "open", "descend", tolerance=0.008),
        Waypoint(_p(a, grasp_dz), "closed", "grasp", tolerance=0.02, hold_steps=GRASP_HOLD),
        Waypoint((float(a[0]), float(a[1]), carry_z), "closed", "lift", tolerance=0.02),
        Waypoint((float(place[0]), float(place[1]), carry_z), "closed", "move above cube B", tolerance=0.01),
        Waypoint(_p(place, 0.005 + grasp_dz), "closed", "lower onto cube B", tolerance=0.005),
        Waypoint(_p(place, 0.005 + grasp_dz), "open", "release", tolerance=0.02, hold_steps=RELEASE_HOLD),
        Waypoint(_p(place, HOVER), "open", "retreat", tolerance=0.02),
    ]


PLANNERS: dict[Family, Callable[[TaskState], list[Waypoint]]] = {
    "pick_cube": _plan_pick,
    "push_cube": _plan_slide("push", "behind"),
    "pull_cube": _plan_slide("pull", "beyond"),
    "stack_cube": _plan_stack,
}


def plan_waypoints(family: Family, state: TaskState) -> list[Waypoint]:
    """The expert's plan for `state` (a single-env TaskState)."""
    return PLANNERS[family](state)


@dataclass
class Expert:
    """Waypoint-tracking expert for one family (single env)."""

    family: Family
    gain: float = 1.0
    """Proportional gain: action = gain * (waypoint - tcp) / ACTION_SCALE, clipped to [-1, 1]."""
    waypoints: list[Waypoint] = field(default_factory=list)
    index: int = 0
    held: int = 0

    def reset(self, env) -> None:
        """Plan from the env's current (just reset) state."""
        if env.unwrapped.num_envs != 1:
            raise ValueError(f"experts drive one env, got num_envs={env.unwrapped.num_envs}")
        state = task_state(env, self.family)
        self.waypoints = plan_waypoints(self.family, state)
        self.index, self.held = 0, 0

    @property
    def current_waypoint(self) -> Waypoint:
        return self.waypoints[self.index]

    @property
    def current_subtask(self) -> str:
        return self.current_waypoint.subtask

    def act(self, env) -> torch.Tensor:
        """The (1, 4) action for the env's current state; advances through the plan."""
        if not self.waypoints:
            raise RuntimeError("call Expert.reset(env) before act(env)")
        tcp = env.unwrapped.agent.tcp.pose.p[0].cpu()
        while True:
            wp = self.current_waypoint
            err = torch.tensor(wp.position) - tcp
            reached = float(torch.linalg.norm(err)) <= wp.tolerance
            if reached and self.held >= wp.hold_steps and self.index < len(self.waypoints) - 1:
                self.index, self.held = self.index + 1, 0
                continue
            self.held += int(reached)
            break
        move = (self.gain * err / ACTION_SCALE).clamp(-1.0, 1.0)
        action = torch.cat([move, torch.tensor([GRIPPER_ACTION[wp.gripper]])]).to(torch.float32)
        return action[None].to(env.unwrapped.device)


def make_expert(family: Family, **kwargs) -> Expert:
    """The scripted expert of `family`."""
    if family not in PLANNERS:
        raise ValueError(f"family must be one of {list(PLANNERS)}, got {family!r}")
    return Expert(family=family, **kwargs)
