"""Policy rollouts in a setting: the measure, collect and evaluate stages all run through here.

One environment per call (the factory's CPU simulation by default, or a batch of `num_envs`
GPU-simulated envs); episode i of a setting resets with env seed `setting.seed + offset + i`
and sampler seed derived from it, so the same model in the same setting sees the same starts
and the same flow noise: evaluations are reproducible and comparable across rounds.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from sentinel.boundary import SettingResult
from sentinel.controller import SentinelController


@dataclass
class Rollout:
    setting: str
    instruction: str
    env_seed: int
    sampler_seed: int
    success: bool
    steps: int
    obs: np.ndarray = field(repr=False)      # (steps + 1, 32)
    actions: np.ndarray = field(repr=False)  # (steps, 4)
    status: np.ndarray = field(default=None, repr=False)  # (steps,) int8: status the action was conditioned on
    step_memory: tuple[str, ...] = field(default=(), repr=False)  # thought memory in effect per step
    thoughts: tuple[str, ...] = field(default=(), repr=False)  # readable thought log ("step k [status] text")
    self_labelled = True  # statuses and memories are the policy's own, not labels


def sampler_seed(env_seed: int, attempt: int = 0) -> int:
    return (env_seed * 1_000_003 + attempt * 7919) % (2**31 - 1)


def run_episodes(
    env,
    controller: SentinelController,
    setting,
    env_seeds: list[int],
    attempts: list[int] | None = None,
    record: bool = False,
) -> list[Rollout]:
    """Run one episode per env seed (sequentially on CPU; `num_envs` at a time on GPU)."""
    attempts = attempts if attempts is not None else [0] * len(env_seeds)
    n_env = getattr(env.unwrapped, "num_envs", 1)
    out: list[Rollout] = []
    for start in range(0, len(env_seeds), n_env):
        seeds, atts = env_seeds[start:start + n_env], attempts[start:start + n_env]
        out += _run_batch(env, controller, setting, seeds, atts, record)
    return out


def _run_batch(env, controller, setting, seeds, attempts, record) -> list[Rollout]:
    n = len(seeds)
    obs, _ = env.reset(seed=seeds if n > 1 else seeds[0])
    controller.reset(sampler_seed(seeds[0], attempts[0]))
    obs = torch.as_tensor(obs)[:n]
    done = torch.zeros(n, dtype=torch.bool)
    success = torch.zeros(n, dtype=torch.bool)
    steps = torch.zeros(n, dtype=torch.long)
    obs_hist, act_hist, status_hist, mem_hist = [obs.cpu().numpy()], [], [], []
    for _ in range(setting.max_episode_steps):
        action = controller.act(obs.cpu())
        status_hist.append(controller.step_status)
        mem_hist.append(controller.step_memory)
        obs, _, terminated, truncated, info = env.step(action)
        obs = torch.as_tensor(obs)[:n]
        s = torch.as_tensor(info["success"]).reshape(-1)[:n].cpu()
        steps += (~done).long()
        success |= s & ~done
        done |= s | torch.as_tensor(terminated).reshape(-1)[:n].cpu() | torch.as_tensor(truncated).reshape(-1)[:n].cpu()
        if record:
            obs_hist.append(obs.cpu().numpy())
            act_hist.append(action.cpu().numpy())
        if bool(done.all()):
            break
    res = []
    for i in range(n):
        T = int(steps[i])
        o = np.stack([h[i] for h in obs_hist[: T + 1]]) if record else np.zeros((0, 32), np.float32)
        a = np.stack([h[i] for h in act_hist[:T]]) if record and T else np.zeros((0, 4), np.float32)
        log = tuple(r.line() for r in controller.log if r.env == i and r.step < T)
        res.append(Rollout(setting.name, setting.instruction, seeds[i], sampler_seed(seeds[i], attempts[i]),
                           bool(success[i]), T, o.astype(np.float32), a.astype(np.float32),
                           np.array([h[i] for h in status_hist[:T]], np.int8),
                           tuple(h[i] for h in mem_hist[:T]), log))
    return res


def evaluate(env, controller, setting, episodes: int, seed_offset: int = 0) -> SettingResult:
    """Success rate of the controller's policy over `episodes` seeded episodes."""
    t0 = time.perf_counter()
    seeds = [setting.seed + seed_offset + i for i in range(episodes)]
    calls = reasoning = 0
    rolls: list[Rollout] = []
    n_env = getattr(env.unwrapped, "num_envs", 1)
    for start in range(0, len(seeds), n_env):  # one batch at a time, to count its policy calls
        rolls += run_episodes(env, controller, setting, seeds[start:start + n_env])
        calls, reasoning = calls + controller.calls, reasoning + controller.reasoning_calls
    return SettingResult(
        setting=setting.name,
        successes=sum(r.success for r in rolls),
        episodes=len(rolls),
        mean_steps=float(np.mean([r.steps for r in rolls])),
        seconds=time.perf_counter() - t0,
        reasoning_fraction=reasoning / max(calls, 1),
        thoughts=list(rolls[0].thoughts) if rolls else [],
    )
