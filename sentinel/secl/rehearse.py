"""Rehearsal: fresh successes in the settings the deployed model has mastered, beside the round's
boundary data (`collect.rehearse`).

A round trains only on its boundary, and replay (`sentinel/secl/replay.py`) only brings back
settings an earlier round collected in. A setting mastered from round 0 is never collected in, so
nothing in the training set holds its behaviour: in three 10-round frontier runs (with and without
replay, 2 or 10 Euler steps) pull_tight_goal drifted from 1.00 to 0.73-0.83 on fresh starts while
the rounds trained on push settings (`bench.forgetting --trace`). Each round's gate saw a pooled
loss of a point or two and promoted.

Rehearsal runs `collect.rehearse` episodes (one attempt per start) in each setting the round
measured at SR >= `gate.mastered` outside its boundary, and keeps their successes: the deployed
model's own behaviour where it is good, an anchor the adapter trains on beside the boundary's rows.
It costs episodes, not files: about `rehearse` x (mastered settings) episodes of the deployed model.

Seeds: the round's collection block (`envs.seeds.collection_block`). A rehearsed setting is not in
the round's boundary, so no other attempt of this round reads its block, and each round (retry,
replicate) has its own; no evaluation seed enters training.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from envs.settings import Setting
from sentinel.boundary import SettingResult
from sentinel.config import LoopConfig
from sentinel.secl import collect
from sentinel.secl.collect import Dataset
from sentinel.secl.executor import Executor, Model, gather
from sentinel.secl.log import RoundLog


@dataclass
class Rehearsed:
    dataset: Dataset                                      # the boundary's rollouts + the rehearsed successes
    per_setting: dict[str, int] = field(default_factory=dict)  # setting -> successes kept
    stats: list = field(default_factory=list, repr=False)      # the rehearsal's CollectStats, one per setting
    rollouts: list = field(default_factory=list, repr=False)   # the training set's rollouts (empty: unchanged)


def mastered(before: list[SettingResult], settings: list[Setting], boundary: list[str],
             cfg: LoopConfig) -> list[Setting]:
    """The settings to rehearse: measured this round at SR >= `gate.mastered`, not in `boundary`,
    in grid order; none when `collect.rehearse` is 0."""
    if not cfg.collect.rehearse:
        return []
    good = {r.setting for r in before if r.episodes and r.sr >= cfg.gate.mastered}
    return [s for s in settings if s.name in good and s.name not in boundary]


def submit(executor: Executor, model: Model, settings: list[Setting], cfg: LoopConfig, round_: int, attempt: int,
           log: RoundLog) -> list:
    """One job per setting: `collect.rehearse` starts, one attempt each, every success kept."""
    if not settings:
        return []
    n = cfg.collect.rehearse
    plain = cfg.collect.model_copy(update={"strategy": "successes", "starts": n, "attempts": 1, "budget": n,
                                           "hindsight": 0, "reverse_starts": 0, "branch_failures": 0})
    return collect.submit(executor, model, settings, cfg.model_copy(update={"collect": plain}), round_, attempt, log)


def mix(dataset: Dataset, futures: list, path: Path, timeout_s: float) -> Rehearsed:
    """`dataset` with the rehearsed successes of `futures` appended, saved at `path`; unchanged (the
    same file) when none succeeded."""
    from sentinel import workers

    stats = gather(futures, timeout_s) if futures else []
    taken = [r for st in stats for r in st.rollouts]
    per_setting = {st.setting: st.kept for st in stats}
    if not taken:
        return Rehearsed(dataset, per_setting, stats)
    fresh = workers.load_rollouts(dataset.path) if dataset.episodes else []
    return Rehearsed(collect.save(fresh + taken, path), per_setting, stats, fresh + taken)
