"""EC-Gen's pure logic (Sentinel-VLA sec. 3.2, appendix A): task plans, the error-injection
operator Phi, recovery sequences, the status label rule and per-step thoughts.

No simulator here: `envs.ecgen_data` drives the expert and stores the data.

For an expert plan tau = <w_0 .. w_{N-1}>, w_i = <e_i, g_i> (TCP position, gripper), an injection
at j replaces w_j by w'_j and inserts the recovery::

    gripper   w'_j = <e_j, g_{j-1}>              <.., w_{j-1}, w'_j, w_trans, w_j, ..>
    pose      w'_j = <e_j + Delta_pose, g_j>     <.., w_{j-1}, w'_j, w_trans, w_j, ..>
    semantic  w'_j = <e_j + v_shift, g_j>        <.., w_{j-1}, w'_j, w_j, ..>
              v_shift = p_distractor - p_object

w_trans sits `lift` metres straight above w'_j with w'_j's (erroneous) gripper state, and has
its own recovery subtask ("back off from the red cube").
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Literal, get_args

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from envs.experts import Waypoint
from envs.thoughts import ERROR, INITIAL, NEW_SUBTASK, NORMAL, plan_thought, recovery_thought, subtask_thought

__all__ = [
    "ERROR_SITES", "ERROR_STEPS", "ERROR_TYPES", "ECGenConfig", "ErrorType", "INITIAL_STEPS", "Injection",
    "Kind", "NEW_SUBTASK_STEPS", "TASK_OBJECTS", "TASK_PLANS", "WAYPOINT_REFERENCES", "action_mask",
    "check_error_type", "check_plan", "check_spec", "gripper_changes", "inject", "recovery_plan", "recovery_text",
    "sample_pose_delta", "semantic_shift", "status_labels", "step_thoughts", "task_plan", "valid_error_types",
]

ErrorType = Literal["gripper", "pose", "semantic"]
ERROR_TYPES: tuple[ErrorType, ...] = get_args(ErrorType)
Kind = Literal["normal", "error", "transition"]
Vec3 = tuple[float, float, float]

INITIAL_STEPS = 5
"""Appendix A.2: the first 5 steps of each trajectory are Initial."""
NEW_SUBTASK_STEPS = 5
"""Appendix A.2: the first 5 steps of each non-erroneous subtask (but the first) are New-subtask."""
ERROR_STEPS = 10
"""Appendix A.2: the last 10 steps of the error waypoint's execution are Error."""

TASK_PLANS: dict[str, tuple[str, ...]] = {
    "pick_cube": ("reach above cube", "descend", "grasp", "carry to goal"),
    "push_cube": ("reach behind cube", "lower", "push to goal"),
    "pull_cube": ("reach beyond cube", "lower", "pull to goal"),
    "stack_cube": ("reach above cube A", "descend", "grasp", "lift", "move above cube B",
                   "lower onto cube B", "release", "retreat"),
}
"""The task plan P of each family, written once per task: the subtasks of its expert waypoints."""
TASK_OBJECTS: dict[str, dict[str, str]] = {
    "pick_cube": {"object": "red cube", "distractor": "yellow cube"},
    "push_cube": {"object": "blue cube", "distractor": "yellow cube"},
    "pull_cube": {"object": "blue cube", "distractor": "yellow cube"},
    "stack_cube": {"object": "red cube", "distractor": "green cube"},
}
"""Names of each family's manipulated object and of the object a semantic error confuses it with."""
WAYPOINT_REFERENCES: dict[str, tuple[str, ...]] = {
    "pick_cube": ("red cube", "red cube", "red cube", "goal"),
    "push_cube": ("blue cube", "blue cube", "goal region"),
    "pull_cube": ("blue cube", "blue cube", "goal region"),
    "stack_cube": ("red cube",) * 4 + ("green cube",) * 4,
}
"""What each waypoint is aimed at (the reflections' and the transition subtask's reference)."""
ERROR_SITES: dict[str, dict[ErrorType, tuple[int, ...]]] = {
    "pick_cube": {"gripper": (2,), "pose": (0, 1, 3), "semantic": (0,)},
    "push_cube": {"gripper": (), "pose": (0, 1), "semantic": (0,)},
    "pull_cube": {"gripper": (), "pose": (0, 1), "semantic": (0,)},
    "stack_cube": {"gripper": (2, 6), "pose": (0, 1, 4, 5), "semantic": ()},
}
"""Waypoint indices j each error type may use: gripper = where the gripper state changes, pose =
approach and placement waypoints, semantic = the waypoint that approaches the object (and only
with a distractor in the scene)."""


def _valid_list(values: Sequence[str]) -> str:
    return ", ".join(values)


def task_plan(family: str) -> tuple[str, ...]:
    """The plan of `family`; ValueError if it has none."""
    if family not in TASK_PLANS:
        raise ValueError(f"task plan: no plan for family {family!r} (plans exist for {_valid_list(TASK_PLANS)})")
    return TASK_PLANS[family]


def check_plan(family: str, waypoints: Sequence[Waypoint]) -> None:
    """The expert's waypoint subtasks must be exactly the family's task plan."""
    got = tuple(w.subtask for w in waypoints)
    if got != task_plan(family):
        raise ValueError(f"task plan of {family!r} is {list(TASK_PLANS[family])} but the expert planned {list(got)}")


def gripper_changes(waypoints: Sequence[Waypoint]) -> tuple[int, ...]:
    """Indices j >= 1 where g_j != g_{j-1}."""
    return tuple(j for j in range(1, len(waypoints)) if waypoints[j].gripper != waypoints[j - 1].gripper)


def check_error_type(error: str) -> ErrorType:
    if error not in ERROR_TYPES:
        raise ValueError(f"unknown error type {error!r}; valid: {_valid_list(ERROR_TYPES)}")
    return error  # type: ignore[return-value]


def valid_error_types(setting) -> tuple[ErrorType, ...]:
    """Error types that exist in `setting` (a Setting): semantic needs `distractor: true`."""
    sites = ERROR_SITES.get(setting.family)
    if sites is None:
        raise ValueError(f"task plan: no plan for family {setting.family!r} (setting {setting.name!r})")
    has_distractor = bool(setting.env_kwargs.get("distractor", False))
    return tuple(t for t in ERROR_TYPES if sites[t] and (t != "semantic" or has_distractor))


def semantic_shift(setting, object_pos: Sequence[float], distractor_pos: Sequence[float] | None) -> Vec3:
    """v_shift = p_distractor - p_object; ValueError if `setting` has no distractor."""
    if not setting.env_kwargs.get("distractor", False) or distractor_pos is None:
        raise ValueError(f"semantic error needs a distractor, but setting {setting.name!r} has none "
                         "(set env_kwargs distractor: true)")
    return tuple(float(d) - float(o) for d, o in zip(distractor_pos, object_pos))  # type: ignore[return-value]


@dataclasses.dataclass(frozen=True)
class Injection:
    """An injected error: the executed waypoints and the kind of each."""

    error: ErrorType
    j: int
    """Index of w_j in the expert plan (and of w'_j in `waypoints`)."""
    offset: Vec3
    """Translation added to e_j (Delta_pose or v_shift; zeros for a gripper error)."""
    waypoints: tuple[Waypoint, ...]
    kinds: tuple[Kind, ...]

    @property
    def transition(self) -> Waypoint | None:
        return self.waypoints[self.j + 1] if self.error != "semantic" else None


def inject(
    waypoints: Sequence[Waypoint], j: int, error: str, offset: Sequence[float] | None = None, *,
    hold: int = 5, lift: float = 0.015, transition_subtask: str = "back off", family: str = "",
) -> Injection:
    """Phi(w_j, error) plus its recovery sequence.

    `offset` is Delta_pose (pose) or v_shift = p_distractor - p_object (semantic), and must be
    None for a gripper error. The erroneous waypoint holds at least `hold` steps so the error
    shows in the state. `family` only names the plan in error messages.
    """
    error = check_error_type(error)
    plan = list(waypoints)
    who = f" of {family}" if family else ""
    if not 0 <= j < len(plan):
        raise ValueError(f"waypoint index j={j} out of range for the plan{who} of {len(plan)} waypoints")
    w = plan[j]
    if error == "gripper":
        if offset is not None:
            raise ValueError(f"a gripper error takes no offset, got offset={tuple(offset)}")
        if j < 1 or w.gripper == plan[j - 1].gripper:
            raise ValueError(
                f"gripper error at j={j}{who}: the gripper state does not change there; "
                f"valid j: {list(gripper_changes(plan))}"
            )
        wrong = dataclasses.replace(w, gripper=plan[j - 1].gripper, hold_steps=max(w.hold_steps, hold))
        off: Vec3 = (0.0, 0.0, 0.0)
    else:
        if offset is None or len(offset) != 3:
            raise ValueError(f"a {error} error needs a 3-d offset, got offset={offset!r}")
        off = tuple(float(v) for v in offset)  # type: ignore[assignment]
        pos = tuple(p + d for p, d in zip(w.position, off))
        wrong = dataclasses.replace(w, position=pos, hold_steps=max(w.hold_steps, hold))
    recovery: list[Waypoint] = [wrong]
    kinds: list[Kind] = ["error"]
    if error != "semantic":
        x, y, z = wrong.position
        recovery.append(Waypoint((x, y, z + lift), wrong.gripper, transition_subtask, tolerance=0.02))
        kinds.append("transition")
    executed = plan[:j] + recovery + plan[j:]
    kinds = ["normal"] * j + kinds + ["normal"] * (len(plan) - j)
    return Injection(error, j, off, tuple(executed), tuple(kinds))


def sample_pose_delta(rng: np.random.Generator, magnitude: tuple[float, float], max_elevation: float = 30.0) -> Vec3:
    """Delta_pose: a uniformly random xy heading, elevation in [0, max_elevation] degrees (never
    downward, so the arm does not drive into the table), length uniform in `magnitude`."""
    length = rng.uniform(*magnitude)
    heading = rng.uniform(0.0, 2 * math.pi)
    elev = math.radians(rng.uniform(0.0, max_elevation))
    return (length * math.cos(elev) * math.cos(heading), length * math.cos(elev) * math.sin(heading),
            length * math.sin(elev))


def status_labels(segments: Sequence[int], kinds: Sequence[Kind]) -> np.ndarray:
    """Appendix A.2's status of each step, as int8 indices of envs.thoughts.STATUSES.

    `segments[t]` is the executed-waypoint index whose target produced action t (non-decreasing);
    `kinds[i]` the kind of executed waypoint i. Priority Initial > Error > New-subtask > Normal;
    waypoints passed within a step (no steps) label nothing.
    """
    seg = np.asarray(segments, dtype=np.int64)
    out = np.full(len(seg), NORMAL, dtype=np.int8)
    if len(seg) == 0:
        return out
    if np.any(np.diff(seg) < 0):
        raise ValueError("segments must be non-decreasing (the expert never goes back a waypoint)")
    starts = np.flatnonzero(np.r_[True, seg[1:] != seg[:-1]])
    ends = np.r_[starts[1:], len(seg)]
    runs = [(int(seg[s]), int(s), int(e)) for s, e in zip(starts, ends)]
    for n, (i, s, e) in enumerate(runs):
        if n > 0 and kinds[i] != "error":
            out[s:min(e, s + NEW_SUBTASK_STEPS)] = NEW_SUBTASK
    for i, s, e in runs:
        if kinds[i] == "error":
            out[max(s, e - ERROR_STEPS):e] = ERROR
    out[:INITIAL_STEPS] = INITIAL
    return out


def action_mask(segments: Sequence[int], kinds: Sequence[Kind]) -> np.ndarray:
    """(T,) float32: 0 for actions produced while tracking the erroneous waypoint w'_j, else 1."""
    return np.array([0.0 if kinds[i] == "error" else 1.0 for i in segments], dtype=np.float32)


def recovery_plan(injection: Injection, plan: Sequence[str]) -> tuple[str, ...]:
    """The plan after the error: [transition subtask if any, w_j's subtask, the subtasks after j]."""
    head = (injection.transition.subtask,) if injection.transition is not None else ()
    return head + tuple(plan[injection.j:])


def step_thoughts(
    status: Sequence[int], segments: Sequence[int], waypoints: Sequence[Waypoint], plan: Sequence[str],
    recovery: str | None = None,
) -> list[str | None]:
    """The thought of each step: plan on Initial, the segment's subtask on New-subtask, the
    recovery thought `recovery` on Error, None on Normal."""
    out: list[str | None] = []
    for st, i in zip(status, segments):
        if st == INITIAL:
            out.append(plan_thought(tuple(plan)))
        elif st == NEW_SUBTASK:
            out.append(subtask_thought(waypoints[i].subtask))
        elif st == ERROR:
            if recovery is None:
                raise ValueError("an Error step needs the recovery thought")
            out.append(recovery)
        else:
            out.append(None)
    return out


def recovery_text(injection: Injection, plan: Sequence[str], reflection: str) -> str:
    """Psi_recover's thought for `injection`."""
    return recovery_thought(recovery_plan(injection, plan), reflection)


class ECGenConfig(BaseModel):
    """How EC-Gen perturbs expert episodes."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    error_fraction: float = Field(0.5, description="Share of episodes that get an injected error; the rest are clean "
                                  "expert episodes (Initial / New-subtask / Normal labels only).")
    error_types: tuple[str, ...] = Field(ERROR_TYPES, description="Error types to inject; each error episode draws "
                                         "uniformly among those valid for its setting.")
    pose_magnitude: tuple[float, float] = Field((0.03, 0.06), description="Range (m) of the pose error's translation "
                                                "length, drawn uniformly.")
    error_hold: int = Field(5, description="Minimum steps the arm holds the erroneous waypoint, so the error shows in "
                            "the state.")
    transition_lift: float = Field(0.015, description="Height (m) of the transition waypoint above the erroneous one. "
                                   "Small, because the retried w_j closes the gripper while descending from it: 3 cm "
                                   "made StackCube's retried grasps too high to stack (1 of 11 kept), 1.5 cm keeps 11 "
                                   "of 11.")
    episodes_per_shard: int = Field(25, description="Episode attempts per shard file (the unit of parallel work and of "
                                    "resumption).")
    seed: int = Field(0, description="Generation seed: with the setting seed, shard and attempt index it fixes the "
                      "scene and the error.")

    @field_validator("error_types")
    @classmethod
    def _check_types(cls, v: tuple[str, ...]) -> tuple[str, ...]:
        if not v:
            raise ValueError("error_types must name at least one error type, got ()")
        for t in v:
            if t not in ERROR_TYPES:
                raise ValueError(f"error_types: unknown error type {t!r}; valid: {_valid_list(ERROR_TYPES)}")
        if len(set(v)) != len(v):
            raise ValueError(f"error_types must not repeat a type, got {list(v)}")
        return v

    @model_validator(mode="after")
    def _check(self) -> ECGenConfig:
        if not 0.0 <= self.error_fraction <= 1.0:
            raise ValueError(f"error_fraction must be in [0, 1], got {self.error_fraction}")
        lo, hi = self.pose_magnitude
        if not 0.0 < lo <= hi:
            raise ValueError(f"pose_magnitude must satisfy 0 < min <= max, got {self.pose_magnitude}")
        for name in ("error_hold", "episodes_per_shard"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.transition_lift <= 0:
            raise ValueError(f"transition_lift must be > 0, got {self.transition_lift}")
        if self.seed < 0:
            raise ValueError(f"seed must be >= 0, got {self.seed}")
        return self


def check_spec(cfg: ECGenConfig, settings: Sequence) -> None:
    """Raise before any generation for unknown error types, families without a plan, and
    settings where none of cfg.error_types can be injected."""
    for t in cfg.error_types:
        check_error_type(t)
    for s in settings:
        task_plan(s.family)
        if s.family not in ERROR_SITES:
            raise ValueError(f"task plan: no error sites for family {s.family!r} (setting {s.name!r})")
        if cfg.error_fraction == 0.0:
            continue
        valid = valid_error_types(s)
        if not set(valid) & set(cfg.error_types):
            raise ValueError(
                f"setting {s.name!r}: none of error_types {list(cfg.error_types)} can be injected "
                f"(valid there: {list(valid)}; semantic needs env_kwargs distractor: true, "
                f"push/pull have no gripper change)"
            )
