"""Status labels, thought texts and the thought memory M_t: the contract between EC-Gen (which
writes them) and the Sentinel policy (which learns to produce them).

A thought is plain text with up to three sections, each introduced by a keyword::

    plan : reach above cube ; descend ; grasp ; carry to goal now : reach above cube
    now : descend
    plan : move back above the cube ; grasp ; carry to goal now : move back above the cube
        reflect : when executing grasp the gripper should close on the red cube ...

The memory M_t holds the same three fields (plan, now, reflect). `apply_thought` is the one
update rule, used both to label data and at inference (paper eq. 3):

* Initial      M_t = parse(thought)                  (Psi_plan: a fresh memory)
* Normal       M_t = M_{t-1}                         (no thought)
* New-subtask  M_t = M_{t-1} with the thought's fields replaced   (Psi_update)
* Error        M_t = M_{t-1} with the thought's fields replaced   (Psi_recover)

Dependency-free so data code and model code can share it.
"""
from __future__ import annotations

import re
from dataclasses import dataclass, replace
from functools import cached_property
from typing import Literal

__all__ = [
    "STATUSES", "INITIAL", "NORMAL", "NEW_SUBTASK", "ERROR", "Status", "Memory", "apply_thought",
    "parse_thought", "plan_thought", "subtask_thought", "recovery_thought",
]

Status = Literal["initial", "normal", "new_subtask", "error"]
STATUSES: tuple[Status, ...] = ("initial", "normal", "new_subtask", "error")
"""Status index -> name; datasets store the index (int8)."""
INITIAL, NORMAL, NEW_SUBTASK, ERROR = range(4)
SECTIONS = ("plan", "now", "reflect")
_SECTION_RE = re.compile(r"\b(" + "|".join(SECTIONS) + r")\s*:")


@dataclass(frozen=True)
class Memory:
    """The thought memory M_t: task plan, current subtask and the last error reflection."""

    plan: tuple[str, ...] = ()
    now: str = ""
    reflect: str = ""

    @property
    def empty(self) -> bool:
        return not (self.plan or self.now or self.reflect)

    def render(self) -> str:
        """The memory as text (what the encoder reads as thought-memory tokens)."""
        return self._text

    @cached_property
    def _text(self) -> str:  # rendered once per memory: the controller asks at every env step
        parts = []
        if self.plan:
            parts.append("plan : " + " ; ".join(self.plan))
        if self.now:
            parts.append("now : " + self.now)
        if self.reflect:
            parts.append("reflect : " + self.reflect)
        return " ".join(parts)


def parse_thought(text: str) -> dict[str, object]:
    """The sections a thought sets: {'plan': tuple[str, ...], 'now': str, 'reflect': str} (subset).

    Text before the first keyword is ignored; a repeated section keeps its last value, so any
    generated text parses."""
    out: dict[str, object] = {}
    marks = list(_SECTION_RE.finditer(text))
    for m, nxt in zip(marks, marks[1:] + [None]):
        body = text[m.end(): nxt.start() if nxt else len(text)].strip()
        if m.group(1) == "plan":
            out["plan"] = tuple(p.strip() for p in body.split(";") if p.strip())
        else:
            out[m.group(1)] = " ".join(body.split())
    return out


def apply_thought(memory: Memory, status: int, thought: str | None) -> Memory:
    """M_t from M_{t-1}, the status S_t and the thought generated at t (None on Normal)."""
    if status == NORMAL or thought is None:
        return memory
    base = Memory() if status == INITIAL else memory
    return replace(base, **parse_thought(thought))


def plan_thought(plan: list[str] | tuple[str, ...]) -> str:
    """Psi_plan's output: the task plan, with its first subtask current."""
    if not plan:
        raise ValueError("plan_thought: the task plan is empty")
    return f"plan : {' ; '.join(plan)} now : {plan[0]}"


def subtask_thought(subtask: str) -> str:
    """Psi_update's output: the next current subtask."""
    return f"now : {subtask}"


def recovery_thought(recovery_plan: list[str] | tuple[str, ...], reflection: str) -> str:
    """Psi_recover's output: recovery plan, new current subtask (its first step), reflection."""
    if not recovery_plan:
        raise ValueError("recovery_thought: the recovery plan is empty")
    return f"plan : {' ; '.join(recovery_plan)} now : {recovery_plan[0]} reflect : {reflection}"
