"""Replay: the lineage's earlier kept rollouts beside a round's fresh ones (`collect.replay`).

A round trains only on what it collected in its boundary. On a growing grid the boundary's
families shift (a frontier run admitted mostly push settings), and a mastered setting of another
family can drift (bench.forgetting found pull_tight_goal -25 points over ten rounds). Replay keeps
every setting the lineage trained on in the training set: for each setting that an earlier promoted
round collected in and this round does not, up to `collect.replay` of its kept rollouts, from the
newest round that has it (experience replay, as in continual learning's rehearsal baselines).

    sources: the earlier rounds' fresh collections (paths, newest first): the flow downloads them
             from their round runs (`sentinel.tracking.lineage_datasets`)
    mix:     the round's dataset + the replayed rollouts, saved beside it; its digest keys training

Replay runs no episode: it reads files the lineage logged. The replayed rollouts were kept by the
same rule in their own round (their start's outcome varied, or the task confirmed a relabelled
goal), from collection seeds only, so no evaluation seed enters training.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sentinel.secl import collect
from sentinel.secl.collect import Dataset


@dataclass
class Replayed:
    dataset: Dataset                                     # what the round trains on: fresh + replayed
    per_setting: dict[str, int] = field(default_factory=dict)  # setting -> rollouts replayed
    sources: dict[str, str] = field(default_factory=dict)      # setting -> the file they came from
    rollouts: list = field(default_factory=list, repr=False)   # the training set's rollouts (empty: unchanged)


def pick(sources: list[str], fresh_settings: set[str], per_setting: int,
         seed: int | list[int]) -> tuple[list, dict, dict]:
    """Up to `per_setting` rollouts of each setting of `sources` (newest first) not in
    `fresh_settings`, from the newest source that has it, drawn without replacement by `seed`;
    the rollouts in source order, and how many of each setting came from which file."""
    from sentinel import workers

    rng = np.random.default_rng(seed)
    taken: list = []
    counts: dict[str, int] = {}
    origin: dict[str, str] = {}
    for src in sources:
        by_setting: dict[str, list] = {}
        for r in workers.load_rollouts(src):
            by_setting.setdefault(r.setting, []).append(r)
        for name in sorted(by_setting):
            if name in fresh_settings or name in counts:
                continue  # fresh data this round, or a newer source already replayed it
            rolls = by_setting[name]
            idx = sorted(rng.choice(len(rolls), size=min(per_setting, len(rolls)), replace=False).tolist())
            taken += [rolls[i] for i in idx]
            counts[name], origin[name] = len(idx), str(src)
    return taken, counts, origin


def mix(dataset: Dataset, sources: list[str], per_setting: int, seed: int | list[int], path: Path) -> Replayed:
    """`dataset` with up to `per_setting` rollouts of every earlier setting it lacks (`pick`),
    saved at `path`; unchanged (the same file) when there is nothing to replay."""
    from sentinel import workers

    fresh = workers.load_rollouts(dataset.path) if dataset.episodes else []
    taken, counts, origin = pick(sources, {r.setting for r in fresh}, per_setting, seed) if per_setting else \
        ([], {}, {})
    if not taken:
        return Replayed(dataset)
    return Replayed(collect.save(fresh + taken, path), counts, origin, fresh + taken)
