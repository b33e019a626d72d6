"""Run single-env episodes of a policy on a setting: the loop experts, demos and the CLI share."""
from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import gymnasium as gym
import torch

from envs.experts import make_expert
from envs.factory import make_env
from envs.settings import Setting

__all__ = ["EpisodeResult", "evaluate_expert", "run_episode"]


@dataclass(frozen=True)
class EpisodeResult:
    """Outcome of one episode."""

    seed: int
    success: bool
    """Success at the last step (the episode terminates on success)."""
    steps: int
    seconds: float


def run_episode(
    env: gym.Env, act: Callable[[gym.Env, torch.Tensor], torch.Tensor], seed: int,
    on_reset: Callable[[gym.Env], None] | None = None,
) -> EpisodeResult:
    """Reset `env` (num_envs == 1) with `seed`, then step `act(env, obs)` until terminated or truncated."""
    start = time.perf_counter()
    obs, info = env.reset(seed=seed)
    if on_reset is not None:
        on_reset(env)
    steps, done = 0, False
    while not done:
        obs, _, terminated, truncated, info = env.step(act(env, obs))
        steps += 1
        done = bool(terminated[0]) or bool(truncated[0])
    return EpisodeResult(seed, bool(info["success"][0]), steps, time.perf_counter() - start)


def evaluate_expert(setting: Setting, episodes: int | None = None) -> list[EpisodeResult]:
    """The scripted expert on `episodes` (default: setting.episodes) seeds of `setting`, CPU sim."""
    expert = make_expert(setting.family)
    env = make_env(setting, backend="cpu")
    try:
        return [
            run_episode(env, lambda e, _obs: expert.act(e), setting.episode_seed(i), on_reset=expert.reset)
            for i in range(setting.episodes if episodes is None else episodes)
        ]
    finally:
        env.close()
