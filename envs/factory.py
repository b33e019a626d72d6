"""The one environment factory: a `Setting` in, a wrapped ManiSkill env out.

Wrapper stack, inside out::

    ManiSkill task (gym.make: no obs or reward of its own, pd_ee_delta_pos,
                    TimeLimit = setting.max_episode_steps)
      -> SECLObservation            obs -> (num_envs, 32) state vector
      -> setting.wrappers, in order (observation_noise, action_disturbance)
      -> RecordEpisode              with record_dir: ManiSkill h5 + json, no video
      or InferenceMode              without: reset / step / render without autograd bookkeeping

so recorded observations are what a policy sees (noise included) and recorded actions are
what the policy commanded (before any disturbance).
"""
from __future__ import annotations

import functools
import gc
from typing import Literal

import gymnasium as gym
import torch

import envs.variants  # noqa: F401  (registers SECL-*-v1 with ManiSkill)
from envs.settings import Setting
from envs.wrappers import WRAPPERS, InferenceMode, SECLObservation

__all__ = ["CONTROL_MODE", "OBS_MODE", "REWARD_MODE", "make_env", "resolve_backend"]

CONTROL_MODE = "pd_ee_delta_pos"
"""4-d action in [-1, 1]: TCP dx, dy, dz (1 = 10 cm target offset) and gripper (-1 closed, +1 open)."""
OBS_MODE = "none"
"""ManiSkill computes no observation of its own: `SECLObservation` builds the state vector."""
REWARD_MODE = "none"
"""No reward: the pipeline judges episodes by the task's `success` alone, and the tasks' dense
rewards (more grasp tests and pose algebra) took 10-14% of a CPU step. The
reward ManiSkill returns is then zeros; success, termination and the simulation are unchanged."""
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


@functools.cache
def _freeze_heap() -> None:
    """Once per process, before its first env: collect, then move every object alive now (modules,
    a loaded policy) into the collector's permanent generation (`gc.freeze`).

    ManiSkill runs a full `gc.collect()` every time it builds a scene; in a process holding torch,
    ManiSkill and a policy that scan took about two thirds of building a render-free env
    (docs/benchmarks.md, "Simulator fast paths"). Frozen objects are skipped by it. They are only
    ever freed by reference counting, which is what a process's imports and its cached policies
    need."""
    gc.collect()
    gc.freeze()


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
    _freeze_heap()
    # without render_size no renderer at all: building the robot's render bodies was most of an env's
    # construction (0.6 -> 0.23 s per env, docs/benchmarks.md); the simulation does not use them
    render = {"render_backend": "none"} if render_size is None else {
        "render_mode": "rgb_array", "human_render_camera_configs": {"width": render_size, "height": render_size}}
    env = gym.make(
        setting.env_id,
        num_envs=num_envs,
        obs_mode=OBS_MODE,
        reward_mode=REWARD_MODE,
        control_mode=CONTROL_MODE,
        sim_backend=sim_backend,
        max_episode_steps=setting.max_episode_steps,
        **({"render_mode": None} | render),
        **setting.env_kwargs,
    )
    env = SECLObservation(env, setting.family)
    for spec in setting.wrappers:
        env = WRAPPERS[spec.name](env, **spec.kwargs, seed=setting.seed)
    if record_dir is None:
        return InferenceMode(env)
    from mani_skill.utils.wrappers.record import RecordEpisode

    # a recording env stays a RecordEpisode (callers flush its trajectories), with autograd on: it
    # records scripted experts for datasets, off the rollout path
    return RecordEpisode(env, output_dir=str(record_dir), trajectory_name=setting.name, save_video=False,
                         save_trajectory=True, source_type="secl")
