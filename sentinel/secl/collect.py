"""Collection: the deployed model's rollouts in the boundary settings, and the round's dataset.

Each round (with `collect.fresh_starts`), each retry after a rejected candidate and each replicate
collects on its own block of the collection seed namespace (`envs.seeds.collection_block`). The
dataset is the kept rollouts of every setting in one file; its digest is of every element of every array in that file
(`sentinel.data.arrays_digest`), the cache key of the adapter training that reads it.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from envs import seeds
from envs.settings import Setting
from sentinel.config import LoopConfig
from sentinel.secl.executor import Executor, Model, gather, submit_all
from sentinel.secl.log import RoundLog

if TYPE_CHECKING:
    import pandas as pd


@dataclass
class Dataset:
    path: str
    digest: str
    episodes: int
    transitions: int


def submit(executor: Executor, model: Model, settings: list[Setting], cfg: LoopConfig, round_: int, attempt: int,
           log: RoundLog) -> list:
    """One `collect` job per boundary setting, on the round's block of collection seeds."""
    block = seeds.collection_block(cfg.replicate, round_, attempt, cfg.collect.fresh_starts)
    offset = seeds.block_offset(block)
    log.collect_block(block)
    return submit_all(executor, "collect", [dict(model=model, setting=s, cfg=cfg.collect, rollout=cfg.rollout,
                                                 seed_offset=offset) for s in settings])


def save(rollouts: list, path: Path) -> Dataset:
    """`rollouts` saved as a dataset at `path`, with the digest that keys its adapter training."""
    from sentinel import workers
    from sentinel.data import arrays_digest

    saved = workers.save_rollouts(rollouts, path)
    if not rollouts:
        return Dataset(str(saved), "", 0, 0)
    with np.load(saved) as arrays:  # the training cache key: every element of every array train_adapter reads
        digest = arrays_digest(arrays)
    return Dataset(str(saved), digest, len(rollouts), int(sum(r.steps for r in rollouts)))


def finish(futures: list, path: Path, timeout_s: float, log: RoundLog) -> Dataset:
    """The kept rollouts of `submit`'s jobs, saved as the round's dataset at `path`."""
    stats = gather(futures, timeout_s)
    dataset = save([r for st in stats for r in st.rollouts], path)
    log.collected(stats, dataset)
    return dataset


def episodes_table(stats: list) -> pd.DataFrame:
    """One row per collection attempt: setting, seed, its seed namespace, success (the MLflow table
    `collect/episodes.json`)."""
    import pandas as pd

    return pd.DataFrame([{"setting": st.setting, "seed": seed, "namespace": ns, "success": bool(ok)}
                         for st in stats for seed, ns, ok in st.episodes],
                        columns=["setting", "seed", "namespace", "success"])


def features(rollouts: list) -> dict[str, np.ndarray]:
    """The arrays the dataset is shown by (its MLflow dataset input's schema and profile)."""
    out = {"obs": np.concatenate([r.obs for r in rollouts]), "actions": np.concatenate([r.actions for r in rollouts]),
           "steps": np.array([r.steps for r in rollouts], np.int64)}
    if any(r.advantage is not None for r in rollouts):  # 'advantage': failures are in it too
        out |= {"success": np.array([r.success for r in rollouts], bool),
                "advantage": np.array([r.advantage for r in rollouts], np.float64)}
    return out
