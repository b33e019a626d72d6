"""The frontier's edit space: new settings made from existing ones, one knob rung at a time.

A `Knob` is one axis along which a family's task gets harder: a task knob (`env_kwargs` of
`envs/variants.py`) or a wrapper parameter (`envs/wrappers.py`). Each has a ladder of values,
easiest first, inside the range the default grid already runs (so the simulator builds it and
the scripted experts solve it). `edit(setting, knob, "harder")` moves a setting one rung along a
knob and gives the child `Setting`, named after its parent and the edit
(`<parent>__<knob>_<value>`, stable: the same edit of the same parent is the same setting in
every run), with the parent's seed, budget and step limit. `propose` turns a round's success
rates into edits: mastered settings (SR above the band) one rung harder, settings below the band
one rung easier, spread over parents (round robin in a seeded order), never a setting already
known. What is admitted, with its parent and edit, is the `Admission` record the round logs (the
grid's family tree).

Pure: no simulator, no torch. Screening the proposals on the policy is `sentinel/secl/frontier.py`.
"""
from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any, Literal

import numpy as np
import yaml

from envs.families import FAMILIES, Family
from envs.settings import Setting, SettingsGrid, WrapperSpec

__all__ = ["KNOBS", "Admission", "Edit", "Knob", "child_name", "edit", "edits", "grid_yaml", "held_out", "knob_value",
           "propose", "replay"]

Direction = Literal["harder", "easier"]
SLIDES: tuple[Family, ...] = ("push_cube", "pull_cube")
NO_DISTRACTOR: tuple[Family, ...] = tuple(f for f in FAMILIES if f != "stack_cube")  # cube B is stack's


@dataclass(frozen=True)
class Knob:
    """One axis of difficulty. `where`: "env" (a task kwarg) or a wrapper's name; `field`: the
    kwarg or the wrapper parameter; `ladder`: its values, easiest first; `nominal`: its value in a
    setting that does not set it (a wrapper absent: the value that makes it a no-op)."""

    name: str
    where: Literal["env", "action_disturbance", "observation_noise"]
    field: str
    ladder: tuple[Any, ...]
    nominal: Any
    families: tuple[Family, ...] = FAMILIES

    def __post_init__(self):
        if len(self.ladder) < 2 or len(set(self.ladder)) != len(self.ladder):
            raise ValueError(f"knob {self.name!r}: a ladder needs two or more distinct rungs, got {self.ladder}")
        steps = np.sign(np.diff([float(v) for v in self.ladder]))
        if not (np.all(steps > 0) or np.all(steps < 0)):
            raise ValueError(f"knob {self.name!r}: its ladder must be monotone, got {self.ladder}")

    @property
    def sign(self) -> float:
        """+1 where a larger value is harder, -1 where a smaller one is."""
        return float(np.sign(float(self.ladder[1]) - float(self.ladder[0])))

    def step(self, value: Any, direction: Direction) -> Any | None:
        """The next rung from `value` (on the ladder or between rungs) toward `direction`; None at
        the end of the ladder."""
        want = self.sign if direction == "harder" else -self.sign
        ahead = [v for v in self.ladder if want * (float(v) - float(value)) > 1e-12]
        return min(ahead, key=lambda v: abs(float(v) - float(value))) if ahead else None


KNOBS: tuple[Knob, ...] = (
    Knob("cube", "env", "cube_half_size", (0.025, 0.02, 0.0175, 0.015), 0.02),
    Knob("spawn", "env", "spawn_half_size", (0.05, 0.1, 0.125, 0.15, 0.2), 0.1),
    Knob("thresh", "env", "goal_thresh", (0.04, 0.025, 0.02, 0.015, 0.01), 0.025, ("pick_cube",)),
    Knob("radius", "env", "goal_radius", (0.15, 0.1, 0.07, 0.05, 0.03, 0.02), 0.1, SLIDES),
    Knob("mass", "env", "cube_density", (1000.0, 3000.0, 10000.0), 1000.0),
    Knob("qpos", "env", "robot_init_qpos_noise", (0.02, 0.05, 0.1, 0.15, 0.2), 0.02),
    Knob("distractor", "env", "distractor", (False, True), False, NO_DISTRACTOR),
    Knob("disturb", "action_disturbance", "prob", (0.0, 0.05, 0.1, 0.2), 0.0),
    Knob("obsnoise", "observation_noise", "std", (0.0, 0.0025, 0.005, 0.01), 0.0),
)
"""The edit space. Ladders end where the default grid's hardest settings sit (a 3 cm cube, +-20 cm
spawn, a 1 cm goal, 10x density, 0.2 rad joint noise, observation noise 0.005) or a rung past it."""
BY_NAME = {k.name: k for k in KNOBS}
WRAPPER_DEFAULTS = {"action_disturbance": {"prob": 0.05, "magnitude": 0.1}, "observation_noise": {"std": 0.0}}


@dataclass(frozen=True)
class Edit:
    """One rung along one knob: what made a child from its parent."""

    parent: str
    knob: str
    before: Any
    after: Any
    direction: Direction

    def describe(self) -> str:
        return f"{self.parent}: {self.knob} {self.before} -> {self.after} ({self.direction})"


@dataclass(frozen=True)
class Admission:
    """An admitted setting in the grid's family tree: its edit, the round that admitted it and the
    SR its screening measured (the episodes it took)."""

    name: str
    parent: str
    knob: str
    before: Any
    after: Any
    direction: Direction
    round: int
    screened_sr: float
    screened_episodes: int

    @classmethod
    def of(cls, e: Edit, name: str, round_: int, sr: float, episodes: int) -> Admission:
        return cls(name, e.parent, e.knob, e.before, e.after, e.direction, round_, sr, episodes)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def knob_value(setting: Setting, knob: Knob) -> Any:
    """The setting's value of `knob` (its nominal where the setting does not set it)."""
    if knob.where == "env":
        return setting.env_kwargs.get(knob.field, knob.nominal)
    for w in setting.wrappers:
        if w.name == knob.where:
            return w.kwargs.get(knob.field, WRAPPER_DEFAULTS[knob.where][knob.field])
    return knob.nominal


def _fmt(value: Any) -> str:
    if isinstance(value, bool):
        return "on" if value else "off"
    return f"{float(value):g}".replace(".", "p").replace("-", "m")


def child_name(parent: str, knob: Knob, value: Any) -> str:
    """`<parent>__<knob>_<value>` (a '.' is a 'p'): the same edit of the same parent, the same name."""
    return f"{parent}__{knob.name}_{_fmt(value)}"


def _with_value(setting: Setting, knob: Knob, value: Any) -> dict[str, Any]:
    """The fields of `setting` with `knob` set to `value`."""
    data = setting.model_dump()
    nominal = value == knob.nominal  # back at the nominal value: the knob is left unset (the wrapper off)
    if knob.where == "env":
        data["env_kwargs"] = {k: v for k, v in setting.env_kwargs.items() if k != knob.field}
        data["env_kwargs"] |= {} if nominal else {knob.field: value}
        return data
    wrappers, found = [], False
    for w in setting.wrappers:
        if w.name == knob.where:
            found = True
            if nominal:
                continue
            w = WrapperSpec(name=w.name, kwargs={**w.kwargs, knob.field: value})
        wrappers.append(w.model_dump())
    if not found and not nominal:
        wrappers.append({"name": knob.where, "kwargs": {**WRAPPER_DEFAULTS[knob.where], knob.field: value}})
    data["wrappers"] = wrappers
    return data


def edit(setting: Setting, knob: Knob | str, direction: Direction) -> tuple[Setting, Edit] | None:
    """`setting` one rung `direction` along `knob`: (the child, its edit); None where the knob does
    not apply to its family or its ladder ends there. The child is validated as any setting is."""
    knob = BY_NAME[knob] if isinstance(knob, str) else knob
    if setting.family not in knob.families:
        return None
    before = knob_value(setting, knob)
    after = knob.step(before, direction)
    if after is None:
        return None
    data = _with_value(setting, knob, after) | {"name": child_name(setting.name, knob, after)}
    return Setting.model_validate(data), Edit(setting.name, knob.name, before, after, direction)


def edits(setting: Setting, direction: Direction) -> list[tuple[Setting, Edit]]:
    """Every one-rung edit of `setting` toward `direction`, in `KNOBS` order."""
    return [e for k in KNOBS if (e := edit(setting, k, direction)) is not None]


def propose(settings: Sequence[Setting], sr: Mapping[str, float], tau_low: float, tau_high: float, limit: int,
            rng: np.random.Generator, known: Iterable[str] = ()) -> list[tuple[Setting, Edit]]:
    """At most `limit` edits: each setting with SR above `tau_high` one rung harder, each below
    `tau_low` one rung easier (settings inside the band, or not measured, are left as they are);
    no child whose name is in `known` or among the settings. Parents take turns in an order drawn
    from `rng`, each parent's edits in an order drawn from it too, so a few parents with many
    knobs do not fill the round."""
    if limit < 0:
        raise ValueError(f"propose: limit must be >= 0, got {limit}")
    taken = set(known) | {s.name for s in settings}
    queues = []
    for s in settings:
        if s.name not in sr:
            continue
        direction: Direction | None = "harder" if sr[s.name] > tau_high else "easier" if sr[s.name] < tau_low else None
        if direction is None:
            continue
        own = [e for e in edits(s, direction) if e[0].name not in taken]
        if own:
            queues.append([own[i] for i in rng.permutation(len(own))])
    queues = [queues[i] for i in rng.permutation(len(queues))]
    out: list[tuple[Setting, Edit]] = []
    while queues and len(out) < limit:
        for q in list(queues):
            if len(out) >= limit:
                break
            child = q.pop(0)
            if child[0].name not in taken:
                out.append(child)
                taken.add(child[0].name)
            if not q:
                queues.remove(q)
    return out


def held_out(settings: Sequence[Setting], n: int, rng: np.random.Generator, depth: tuple[int, int] = (1, 3)) \
        -> list[Setting]:
    """`n` settings no round trains on, from the same edit space as the frontier's proposals: each
    a chain of `depth` (inclusive range) random one-rung edits, harder or easier, of a random
    setting of `settings`; distinct, none a setting of `settings` (by name or by what it sets).
    The same `rng` state gives the same ones (named by their edit chains)."""
    if n < 0:
        raise ValueError(f"held_out: n must be >= 0, got {n}")
    def task(s: Setting) -> str:  # what the setting is, whatever its name (a chain may come back to its parent)
        return json.dumps(s.model_dump(exclude={"name"}), sort_keys=True, default=str)

    names = {s.name for s in settings} | {task(s) for s in settings}
    out: list[Setting] = []
    for _ in range(100 * n):
        if len(out) >= n:
            break
        s = settings[int(rng.integers(len(settings)))]
        for _ in range(int(rng.integers(depth[0], depth[1] + 1))):
            options = [e for d in ("harder", "easier") for e in edits(s, d)]
            if not options:
                break
            s = options[int(rng.integers(len(options)))][0]
        if s.name not in names and task(s) not in names:
            out.append(s)
            names |= {s.name, task(s)}
    if len(out) < n:
        raise ValueError(f"held_out: found only {len(out)} distinct settings of the {n} asked for")
    return out


def replay(settings: Sequence[Setting], admissions: Iterable[Mapping[str, Any]]) -> list[Setting]:
    """`settings` and, in order, every admitted setting of a lineage's family tree (`Admission`
    records, as dicts), each rebuilt from its parent by its edit: how a later flow run gets back
    the grid its lineage grew. An admission whose parent is missing, or whose edit no longer gives
    its name and value, is an error naming it."""
    out = list(settings)
    by = {s.name: s for s in out}
    for a in admissions:
        if a["name"] in by:
            continue
        if a["parent"] not in by:
            raise ValueError(f"frontier: admitted setting {a['name']!r} (round {a.get('round')}) has parent "
                             f"{a['parent']!r}, which is not in the grid")
        made = edit(by[a["parent"]], a["knob"], a["direction"])
        if made is None or made[0].name != a["name"] or made[1].after != a["after"]:
            raise ValueError(f"frontier: admitted setting {a['name']!r} is not what edit {a['knob']} "
                             f"{a['direction']} of {a['parent']!r} gives now (got "
                             f"{made[0].name if made else 'no edit'!r}): the edit space changed")
        out.append(made[0])
        by[made[0].name] = made[0]
    return out


def grid_yaml(grid: SettingsGrid) -> str:
    """`grid` as a YAML grid file (`load_grid` reads it back to the same settings)."""
    rows = []
    for s in grid.settings:
        row = {"name": s.name, "family": s.family, "env_id": s.env_id}
        if s.env_kwargs:
            row["env_kwargs"] = dict(s.env_kwargs)
        if s.wrappers:
            row["wrappers"] = [w.model_dump() for w in s.wrappers]
        rows.append(row | {"episodes": s.episodes, "seed": s.seed, "max_episode_steps": s.max_episode_steps})
    return yaml.safe_dump({"name": grid.name, "settings": rows}, sort_keys=False)
