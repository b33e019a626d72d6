"""Expert demonstrations in ManiSkill's trajectory format (h5 + json), successful episodes only.

`record_demos` drives the scripted expert through `make_env(..., record_dir=...)`, whose
`RecordEpisode` buffers every step; after each episode the buffer is flushed with
`flush_trajectory(save=success)`, so failed attempts are discarded and the h5 holds
consecutive `traj_0..traj_{n-1}`. The json keeps ManiSkill's `env_info` / `episodes` and adds a
`secl` block (setting, family, instruction, state layout, attempt counts), so `load_demos`
needs no side input.
"""
from __future__ import annotations

import json
import logging
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from envs import seeds
from envs.experts import make_expert
from envs.factory import CONTROL_MODE, make_env
from envs.observation import LAYOUT, STATE_DIM
from envs.rollout import run_episode
from envs.settings import Setting

__all__ = ["Episode", "load_demos", "record_demos"]

log = logging.getLogger(__name__)
SOURCE = "secl_scripted_expert"
DEMO_SEED_OFFSET = seeds.DEMOS.start
"""Demos default to seeds in the `demos` namespace (`envs.seeds`), disjoint from the
evaluation's, so a policy is never evaluated on the scenes it was shown."""


@dataclass(frozen=True)
class Episode:
    """One demonstration: T actions and the T + 1 state vectors around them."""

    obs: np.ndarray  # (T + 1, 32) float32
    actions: np.ndarray  # (T, 4) float32
    success: bool
    setting: str
    family: str
    instruction: str
    seed: int | None = None


def record_demos(
    setting: Setting, n_episodes: int, out_dir: str | Path, seed: int | None = None,
    max_attempts: int | None = None,
) -> Path:
    """Record `n_episodes` successful expert episodes of `setting` to `<out_dir>/<setting.name>.h5`.

    Attempt k uses seed + k; the default seed is setting.seed + DEMO_SEED_OFFSET. Stops after `max_attempts`
    (default 2 * n_episodes + 10) and then logs a warning if fewer demos succeeded.
    Returns the h5 path.
    """
    if n_episodes <= 0:
        raise ValueError(f"n_episodes must be > 0, got {n_episodes}")
    max_attempts = 2 * n_episodes + 10 if max_attempts is None else max_attempts
    base_seed = setting.seed + seeds.DEMOS.offset(0, max_attempts) if seed is None else seed
    expert = make_expert(setting.family)
    env = make_env(setting, backend="cpu", record_dir=str(out_dir))
    kept, attempts, failed_seeds = 0, 0, []
    try:
        while kept < n_episodes and attempts < max_attempts:
            result = run_episode(env, lambda e, _obs: expert.act(e), base_seed + attempts, on_reset=expert.reset)
            env.flush_trajectory(save=result.success)
            kept += int(result.success)
            if not result.success:
                failed_seeds.append(result.seed)
            attempts += 1
    finally:
        env.close()
    h5_path = Path(out_dir) / f"{setting.name}.h5"
    _add_metadata(h5_path.with_suffix(".json"), setting, attempts, failed_seeds)
    log.info("%s: kept %d successful demos, %d of %d attempts failed", setting.name, kept, len(failed_seeds), attempts)
    if kept < n_episodes:
        log.warning("%s: only %d of %d demos succeeded within %d attempts", setting.name, kept, n_episodes,
                    max_attempts)
    return h5_path


def _add_metadata(json_path: Path, setting: Setting, attempts: int, failed_seeds: list[int]) -> None:
    data = json.loads(json_path.read_text())
    data["source_type"] = SOURCE
    data["secl"] = {
        "setting_name": setting.name,
        "family": setting.family,
        "instruction": setting.instruction,
        "setting": setting.model_dump(mode="json"),
        "control_mode": CONTROL_MODE,
        "state_dim": STATE_DIM,
        "state_layout": {k: [s.start, s.stop] for k, s in LAYOUT.items()},
        "attempts": attempts,
        "failed_seeds": failed_seeds,
    }
    json_path.write_text(json.dumps(data, indent=2))


def load_demos(h5_path: str | Path) -> list[Episode]:
    """Read the episodes of a `record_demos` file (its json must sit next to it)."""
    h5_path = Path(h5_path)
    meta = json.loads(h5_path.with_suffix(".json").read_text())
    if "secl" not in meta:
        raise ValueError(f"{h5_path.with_suffix('.json')}: no 'secl' metadata; was it written by record_demos?")
    secl = meta["secl"]
    episodes = []
    with h5py.File(h5_path, "r") as f:
        for ep in meta["episodes"]:
            group = f[f"traj_{ep['episode_id']}"]
            episodes.append(Episode(
                obs=np.asarray(group["obs"], dtype=np.float32),
                actions=np.asarray(group["actions"], dtype=np.float32),
                success=bool(ep.get("success", False)),
                setting=secl["setting_name"],
                family=secl["family"],
                instruction=secl["instruction"],
                seed=ep.get("episode_seed"),
            ))
    return episodes
