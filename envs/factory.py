"""The one environment factory: a `Setting` in, a wrapped ManiSkill env out.

Wrapper stack, inside out::

    ManiSkill task (gym.make: no obs of its own, pd_ee_delta_pos, TimeLimit = setting.max_episode_steps)
      -> SECLObservation            obs -> (num_envs, 32) state vector
      -> setting.wrappers, in order (observation_noise, action_disturbance)
      -> RecordEpisode              only with record_dir: ManiSkill h5 + json, no video

so recorded observations are what a policy sees (noise included) and recorded actions are
what the policy commanded (before any disturbance).
"""
from __future__ import annotations

from typing import Literal

import gymnasium as gym
import torch

import envs.variants  # noqa: F401  (registers SECL-*-v1 with ManiSkill)
from envs.settings import Setting
from envs.wrappers import WRAPPERS, SECLObservation

__all__ = ["CONTROL_MODE", "OBS_MODE", "make_env", "resolve_backend"]

CONTROL_MODE = "pd_ee_delta_pos"
"""4-d action in [-1, 1]: TCP dx, dy, dz (1 = 10 cm target offset) and gripper (-1 closed, +1 open)."""
OBS_MODE = "none"
"""ManiSkill computes no observation of its own: `SECLObservation` builds the state vector."""
Backend = Literal["auto", "cpu", "gpu"]


def resolve_backend(backend: Backend, num_envs: int) -> str:
    """ManiSkill sim_backend for `backend`.

    "auto" picks the batched GPU simulator only when CUDA is available and num_envs > 1, so
    single-env runs (experts, demos, tests) are the same CPU simulation on every machine.
    """
    if num_envs < 1:
        raise ValueError(f"num_envs must be >= 1, got {num_envs}")
    if backend == "auto":
        backend = "gpu" if num_envs > 1 and torch.cuda.is_available() else "cpu"
    if backend == "cpu":
        if num_envs > 1:
            raise ValueError(
                f"num_envs={num_envs} needs the GPU simulator (backend='gpu' on a CUDA machine): "
                "ManiSkill has no CPU vectorisation; on the CPU run one env per process"
            )
        return "physx_cpu"
    if backend == "gpu":
        if not torch.cuda.is_available():
            raise ValueError("backend='gpu' needs CUDA, but torch.cuda.is_available() is False")
        return "physx_cuda"
    raise ValueError(f"backend must be 'auto', 'cpu' or 'gpu', got {backend!r}")


def make_env(
    setting: Setting, backend: Backend = "auto", num_envs: int = 1, record_dir: str | None = None,
    render_size: int | None = None,
) -> gym.Env:
    """Build the env of `setting`.

    `reset(seed=...)` / `step(action)` return ManiSkill's batched torch tensors:
    obs (num_envs, 32) float32, info["success"] (num_envs,) bool. Actions are (num_envs, 4).
    With `record_dir`, trajectories go to `<record_dir>/<setting.name>.h5` (+ .json).
    With `render_size`, `env.render()` returns the task's human-view camera at that many pixels square
    (for videos; ManiSkill renders on the CPU Vulkan driver, about 60 ms a frame).
    """
    sim_backend = resolve_backend(backend, num_envs)
    render = {} if render_size is None else {
        "render_mode": "rgb_array", "human_render_camera_configs": {"width": render_size, "height": render_size}}
    env = gym.make(
        setting.env_id,
        num_envs=num_envs,
        obs_mode=OBS_MODE,
        control_mode=CONTROL_MODE,
        sim_backend=sim_backend,
        max_episode_steps=setting.max_episode_steps,
        **({"render_mode": None} | render),
        **setting.env_kwargs,
    )
    env = SECLObservation(env, setting.family)
    for spec in setting.wrappers:
        env = WRAPPERS[spec.name](env, **spec.kwargs, seed=setting.seed)
    if record_dir is not None:
        from mani_skill.utils.wrappers.record import RecordEpisode

        env = RecordEpisode(
            env, output_dir=str(record_dir), trajectory_name=setting.name, save_video=False,
            save_trajectory=True, source_type="secl",
        )
    return env
