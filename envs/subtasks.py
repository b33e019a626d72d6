"""The subtask a state is in, read from the state vector alone: EC-Gen's labels for the policy's own
episodes.

EC-Gen labels an expert episode by the expert's waypoint index (`envs.ecgen.status_labels`); the
policy's own rollouts have no expert, and their statuses and memories are whatever the policy's
reasoner produced. `subtask_of(family, state)` names the task-plan subtask (`envs.ecgen.TASK_PLANS`)
an expert would be executing from `state` (`envs.observation.LAYOUT`), with the experts' own
tolerances (`envs.experts`), and `state_labels(family, obs, steps, execute)` turns an episode's
observations into per-step statuses and thoughts at the policy's decision steps (Initial with the plan at
step 0, New-subtask where the state's subtask is not the memory's, Normal otherwise). A subtask that
comes back (the cube dropped: 'lift' -> 'reach above cube A') is a new subtask like any other.

Why: W_base's stacking failures hover with cube A above cube B while its memory still says an earlier
subtask ('now : move above cube b'); with the memory's subtask set from the state instead, the same
W_base succeeds far more often (`python -m bench.reasoner`; docs/results.md, "The reasoner holds the
boundary back"). Labels from the state teach the reasoner where each subtask ends on the states the
policy itself visits, its failures included.
"""
from __future__ import annotations

from collections.abc import Callable

import numpy as np

from envs.ecgen import TASK_PLANS
from envs.experts import HOVER
from envs.observation import LAYOUT
from envs.thoughts import INITIAL, NEW_SUBTASK, NORMAL, plan_thought, subtask_thought

__all__ = ["LABELLED_FAMILIES", "state_labels", "subtask_of"]

NEAR_XY = 0.02
"""xy distance (m) of the TCP from the object within which the approach is over (the experts' reach
waypoints' tolerance)."""
ALIGNED_SHARE = 0.5
"""Share of the task's own xy tolerance (`goal_tolerance`: cube A counts as on cube B within it) within
which stacking's 'move above cube B' is over and cube A is lowered. The expert's waypoint wants 1 cm;
a policy that hovers 2-5 cm off was told to keep aligning, and with the state's subtask as its memory
W_base stacked less often than at this share (`bench.reasoner`, docs/results.md)."""
AT_HEIGHT = 0.01
"""Height (m) within which a lowering subtask is over."""
OPEN = 0.5
"""Gripper opening (normalised) above which the gripper counts as open."""


def _v(s: np.ndarray, name: str) -> np.ndarray:
    return s[LAYOUT[name]]


def _pick(s: np.ndarray) -> str:
    if _v(s, "is_grasped")[0] > 0.5:
        return "carry to goal"
    omt = _v(s, "object_minus_tcp")
    if np.linalg.norm(omt[:2]) > NEAR_XY or -omt[2] > HOVER + NEAR_XY:
        return "reach above cube"
    if -omt[2] > AT_HEIGHT:                              # above the cube: open, go down; closed, start again
        return "descend" if _v(s, "gripper_opening")[0] > OPEN else "reach above cube"
    return "grasp"


def _slide(verb: str, side: str) -> Callable[[np.ndarray], str]:
    def label(s: np.ndarray) -> str:
        omt, tmo, h = _v(s, "object_minus_tcp"), _v(s, "target_minus_object"), float(_v(s, "cube_half_size")[0])
        d = 1.0 if tmo[0] >= 0 else -1.0                 # direction of travel along x
        behind = d * omt[0] > 0.5 * h                    # the TCP on the far side of the cube from the goal
        if not behind or abs(omt[1]) > NEAR_XY:
            return f"reach {side} cube"
        if -omt[2] > AT_HEIGHT + h:                      # above the cube: not yet down at its height
            return "lower"
        return f"{verb} to goal"
    return label


def _stack(s: np.ndarray) -> str:
    tmo = _v(s, "target_minus_object")
    if _v(s, "is_grasped")[0] > 0.5:
        if np.linalg.norm(tmo[:2]) > ALIGNED_SHARE * float(_v(s, "goal_tolerance")[0]):
            h = float(_v(s, "cube_half_size")[0])
            return "lift" if -tmo[2] < h else "move above cube B"  # not yet clear of cube B's top: lift first
        return "lower onto cube B" if -tmo[2] > AT_HEIGHT else "release"
    if np.linalg.norm(tmo[:2]) <= float(_v(s, "goal_tolerance")[0]) and abs(tmo[2]) <= AT_HEIGHT:
        return "retreat"                                 # cube A rests on cube B, let go
    return _pick(s).replace("reach above cube", "reach above cube A").replace("carry to goal", "lift")


LABELLERS: dict[str, Callable[[np.ndarray], str]] = {
    "pick_cube": _pick, "push_cube": _slide("push", "behind"), "pull_cube": _slide("pull", "beyond"),
    "stack_cube": _stack,
}
LABELLED_FAMILIES = tuple(LABELLERS)


def subtask_of(family: str, state: np.ndarray) -> str:
    """The task-plan subtask of `family` an expert would be executing from `state` (one 32-vector)."""
    if family not in LABELLERS:
        raise ValueError(f"subtask_of: no state labeller for family {family!r} (known: {', '.join(LABELLERS)})")
    out = LABELLERS[family](np.asarray(state, np.float64))
    assert out in TASK_PLANS[family], f"{family}: labelled {out!r}, not a subtask of its plan"
    return out


def state_labels(family: str, obs: np.ndarray, steps: int, execute: int) -> tuple[np.ndarray, list[str | None]]:
    """(status int8 (steps,), thought per step) for an episode of `steps` actions, labelled where the
    policy decides (every `execute` steps from 0) as a reasoner that tracked the state would have
    decided there: Initial with the task plan at step 0; New-subtask with "now : <subtask>" at a later
    decision step whose state's subtask (`subtask_of`) differs from the memory's current one; Normal
    (no thought) everywhere else. The memory these labels build is updated only at decision steps, as
    the controller updates it, so each row's memory before its step is the one inference would hold."""
    if execute <= 0:
        raise ValueError(f"state_labels: execute must be > 0, got {execute}")
    plan = TASK_PLANS[family]
    status = np.full(steps, NORMAL, np.int8)
    thoughts: list[str | None] = [None] * steps
    if steps:
        status[0], thoughts[0] = INITIAL, plan_thought(plan)   # the plan's first subtask is current
    now = plan[0]
    for t in range(execute, steps, execute):
        here = subtask_of(family, obs[t])
        if here != now:
            status[t], thoughts[t], now = NEW_SUBTASK, subtask_thought(here), here
    return status, thoughts
