"""Which settings a round measures, so its cost does not grow with the grid (`schedule.rotate`).

With `schedule.rotate` = 0 (the default) a round measures every setting, as the paper's loop does.
With R > 0 a round measures
- the *watched* settings: never measured, last measured SR within `schedule.margin` of the band
  (they may be, or soon be, boundary settings), or *flagged*: last measured at least
  `schedule.flag_drop` below the mean of its `schedule.reference` measurements before (forgetting:
  measured again every round until it recovers; in the band it is learnt again);
- and R of the rest (mastered and too-hard settings), the least recently measured first (ties in
  grid order),
every setting when the round is a multiple of `schedule.full_every` (> 0). A setting of the rest is
so measured at least once every ceil(rest / R) rounds, and a round measures at most
watched + R settings. The frontier admits settings at the band's edges, so the watched set grows
with the grid; `schedule.max_measured` (> R) caps the round at that many settings: the R rotated,
then the flagged, the never measured and the near-band ones least recently measured first
(`capped`), so a near-band setting waits a round or more when there are too many. Measured means: the deployed
model's SR before and the candidate's after on the evaluation seeds, the selection test, and the
gate's mastered set. A setting not measured in a round has no cell in that round's matrix row;
the matrix's metrics carry its last SR forward (`sentinel/forgetting.py`).

`history` is the lineage's matrix up to the deployed model (index: round, columns: settings).
Pure: no simulator, no MLflow. `bench.schedule` simulates its cost and forgetting-detection power.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pandas as pd

from envs.settings import Setting
from sentinel.config import LoopConfig


@dataclass(frozen=True)
class Plan:
    """A round's measured settings (`active`, grid order) and why each is in it."""

    active: list[Setting]
    watched: list[str] = field(default_factory=list)   # unmeasured, near the band, or flagged
    flagged: list[str] = field(default_factory=list)   # among the watched: dropped below their recent mean
    rotated: list[str] = field(default_factory=list)   # the rest's least recently measured
    skipped: list[str] = field(default_factory=list)   # not measured this round
    full: bool = True                                   # every setting (rotation off, or a full round)

    def as_dict(self) -> dict:
        return {"measured": [s.name for s in self.active], "watched": self.watched, "flagged": self.flagged,
                "rotated": self.rotated, "skipped": self.skipped, "full": self.full}


def last_measured(history: pd.DataFrame | None, reference: int = 3) -> dict[str, tuple[int, float, float]]:
    """Per setting with a measured cell: (its last measured round, that SR, the mean SR of the up to
    `reference` measurements before it; the last SR itself when there is none)."""
    out: dict[str, tuple[int, float, float]] = {}
    if history is None or history.empty:
        return out
    h = history.sort_index()
    rounds, values = h.index.to_numpy(), h.to_numpy(dtype=float)
    for j, name in enumerate(h.columns):
        seen = ~np.isnan(values[:, j])
        if not seen.any():
            continue
        col, when = values[seen, j], rounds[seen]
        ref = float(col[-1 - reference:-1].mean()) if len(col) > 1 else float(col[-1])
        out[name] = (int(when[-1]), float(col[-1]), ref)
    return out


def plan(settings: list[Setting], history: pd.DataFrame | None, round_: int, cfg: LoopConfig) -> Plan:
    """The settings round `round_` measures (see the module's docstring)."""
    sc = cfg.schedule
    if sc.rotate == 0 or (sc.full_every and round_ % sc.full_every == 0):
        return Plan(list(settings))
    lo, hi = cfg.secl.tau_low - sc.margin, cfg.secl.tau_high + sc.margin
    seen = last_measured(history, sc.reference)
    watched, flagged, rest = [], [], []
    for i, s in enumerate(settings):
        if s.name not in seen:
            watched.append(s.name)
            continue
        when, sr, ref = seen[s.name]
        if ref - sr >= sc.flag_drop - 1e-9:
            flagged.append(s.name)
            watched.append(s.name)
        elif lo <= sr <= hi:
            watched.append(s.name)
        else:
            rest.append((when, i, s.name))
    rotated = {name for _, _, name in sorted(rest)[: sc.rotate]}
    if sc.max_measured and len(watched) + len(rotated) > sc.max_measured:
        watched = capped(watched, flagged, seen, settings, sc.max_measured - len(rotated))
    chosen = set(watched) | rotated
    return Plan([s for s in settings if s.name in chosen], watched, flagged,
                [s.name for s in settings if s.name in rotated],
                skipped := [s.name for s in settings if s.name not in chosen], full=not skipped)


def capped(watched: list[str], flagged: list[str], seen: dict[str, tuple[int, float, float]],
           settings: list[Setting], budget: int) -> list[str]:
    """The `budget` watched settings a capped round measures (`schedule.max_measured`): the flagged
    first (forgetting), then those never measured, then the near-band ones least recently measured
    (ties in grid order); a near-band setting left out is so measured in a later round. Grid order."""
    order = {s.name: i for i, s in enumerate(settings)}

    def rank(name: str) -> tuple:
        tier = 0 if name in flagged else 1 if name not in seen else 2
        return tier, seen[name][0] if name in seen else -1, order[name]

    kept = set(sorted(watched, key=rank)[:max(budget, 0)])
    return [n for n in watched if n in kept]


def cycle(rest: int, rotate: int) -> int:
    """Rounds within which every setting of a `rest` of that size is measured at least once."""
    return math.ceil(rest / rotate) if rotate else 1
