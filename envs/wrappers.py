"""Gymnasium wrappers on ManiSkill's batched torch tensors.

* `SECLObservation` replaces ManiSkill's observation with the fixed 32-d state vector.
* `ObservationNoise` adds Gaussian noise to that vector.
* `ActionDisturbance` is Sentinel-VLA's execution disturbance: with probability `prob` per step
  and env, uniform noise in [-magnitude, magnitude] is added to every action dimension.
* `InferenceMode` (outermost) runs reset, step and render under `torch.inference_mode()`.

The two random wrappers draw from their own `torch.Generator`, seeded at construction with
`seed` and re-seeded by every `reset(seed=...)`, so a seeded episode is reproducible.
Their parameters are pydantic models (`WRAPPER_PARAMS`) so settings validate them up front.
"""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from envs.families import Family
from envs.observation import GRASP_INFO, STATE_DIM, observe

__all__ = [
    "ActionDisturbance", "ActionDisturbanceParams", "InferenceMode", "ObservationNoise", "ObservationNoiseParams",
    "SECLObservation", "WRAPPER_PARAMS", "WRAPPERS",
]


class ActionDisturbanceParams(BaseModel):
    """Parameters of `ActionDisturbance`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    prob: float = Field(0.05, ge=0.0, le=1.0, description="Probability, per step and env, that the action is "
                        "disturbed.")
    magnitude: float = Field(0.1, ge=0.0, description="Half-width of the uniform noise added to each action dimension "
                             "(actions live in [-1, 1]).")


class ObservationNoiseParams(BaseModel):
    """Parameters of `ObservationNoise`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    std: float = Field(..., ge=0.0, description="Standard deviation of the Gaussian noise added to every state-vector "
                       "entry.")


def _seed_of(seed: int | list[int] | None) -> int | None:
    if seed is None:
        return None
    return int(seed[0]) if isinstance(seed, (list, tuple, np.ndarray)) else int(seed)


class _SeededWrapper(gym.Wrapper):
    """Holds a torch.Generator that `reset(seed=s)` re-seeds with `s`."""

    def __init__(self, env: gym.Env, seed: int = 0):
        super().__init__(env)
        self.generator = torch.Generator().manual_seed(seed)

    def reset(self, *, seed=None, options=None):
        if (s := _seed_of(seed)) is not None:
            self.generator.manual_seed(s)
        return self.env.reset(seed=seed, options=options)


class SECLObservation(gym.Wrapper):
    """Replace the observation by the (num_envs, 32) state vector of `envs.observation`.

    Two things make it cheaper and exact:
    * the is-grasped entry comes from the step's own `evaluate()` when the task reports it
      (PickCube `is_grasped`, StackCube `is_cubeA_grasped`), instead of a second contact query;
    * at reset it is 0. PhysX contacts are those of the last simulation step, and a reset runs no
      step: a contact query there reports the previous episode's grasp, so a reused env would
      start some episodes with is-grasped = 1 (measured: 4 of 6 PickCube seeds after another
      episode). No setting starts with an object in the gripper.
    """

    def __init__(self, env: gym.Env, family: Family):
        super().__init__(env)
        self.family = family
        n = env.unwrapped.num_envs
        self.single_observation_space = gym.spaces.Box(-np.inf, np.inf, (STATE_DIM,), np.float32)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (n, STATE_DIM), np.float32)

    def reset(self, *, seed=None, options=None):
        _, info = self.env.reset(seed=seed, options=options)
        grasped = (options or {}).get("is_grasped")  # a reset to a recorded state that holds the object
        n, dev = self.env.unwrapped.num_envs, self.env.unwrapped.device
        grasped = torch.zeros(n, dtype=torch.bool, device=dev) if grasped is None else \
            torch.as_tensor(grasped, dtype=torch.bool, device=dev).reshape(n)
        return observe(self.env, self.family, is_grasped=grasped), info

    def step(self, action):
        _, reward, terminated, truncated, info = self.env.step(action)
        grasped = info.get(GRASP_INFO.get(self.family, ""))
        return observe(self.env, self.family, is_grasped=grasped), reward, terminated, truncated, info


class InferenceMode(gym.Wrapper):
    """Run the wrapped env's reset, step and render under `torch.inference_mode()`.

    On the CPU, ManiSkill steps one env with many tiny torch ops (the controller's pose and
    quaternion algebra, the grasp test); without autograd's bookkeeping each op is cheaper, and a
    raw step runs 6-20% faster on three settings (docs/benchmarks.md, "Simulator fast paths"). The
    numbers are the same kernels' numbers, so episodes are bit-identical.

    What these calls return are inference tensors: read them, copy them, compute on them, but do
    not modify one in place outside inference mode (torch refuses with a RuntimeError).
    """

    def reset(self, *, seed=None, options=None):
        with torch.inference_mode():
            return self.env.reset(seed=seed, options=options)

    def step(self, action):
        with torch.inference_mode():
            return self.env.step(action)

    def render(self):
        with torch.inference_mode():
            return self.env.render()


class ObservationNoise(_SeededWrapper):
    """Add N(0, std^2) noise to the state vector (wrap it around `SECLObservation`)."""

    def __init__(self, env: gym.Env, std: float, seed: int = 0):
        super().__init__(env, seed)
        self.std = ObservationNoiseParams(std=std).std

    def _noisy(self, obs: torch.Tensor) -> torch.Tensor:
        if self.std == 0:
            return obs
        noise = torch.randn(obs.shape, generator=self.generator, dtype=obs.dtype)
        return obs + self.std * noise.to(obs.device)

    def reset(self, *, seed=None, options=None):
        obs, info = super().reset(seed=seed, options=options)
        return self._noisy(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self._noisy(obs), reward, terminated, truncated, info


class ActionDisturbance(_SeededWrapper):
    """With probability `prob` per step and env, add U[-magnitude, magnitude] noise to the action.

    The disturbed action is clipped to the action space [-1, 1]. `info["action_disturbed"]`
    ((num_envs,) bool) and `last_disturbed` say which envs were disturbed on the last step.
    """

    def __init__(self, env: gym.Env, prob: float = 0.05, magnitude: float = 0.1, seed: int = 0):
        super().__init__(env, seed)
        params = ActionDisturbanceParams(prob=prob, magnitude=magnitude)
        self.prob, self.magnitude = params.prob, params.magnitude
        self.last_disturbed = torch.zeros(env.unwrapped.num_envs, dtype=torch.bool)

    def disturb(self, action: torch.Tensor) -> torch.Tensor:
        """Return the disturbed action and record which rows were disturbed."""
        action = torch.as_tensor(action, dtype=torch.float32)
        batched = action.ndim == 2
        a = action if batched else action[None]
        n, d = a.shape
        hit = torch.rand(n, generator=self.generator) < self.prob
        noise = (torch.rand((n, d), generator=self.generator) * 2 - 1) * self.magnitude
        self.last_disturbed = hit
        out = torch.where(hit[:, None].to(a.device), (a + noise.to(a.device)).clamp(-1.0, 1.0), a)
        return out if batched else out[0]

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(self.disturb(action))
        info["action_disturbed"] = self.last_disturbed.clone()
        return obs, reward, terminated, truncated, info


WRAPPERS: dict[str, type[gym.Wrapper]] = {
    "action_disturbance": ActionDisturbance,
    "observation_noise": ObservationNoise,
}
WRAPPER_PARAMS: dict[str, type[BaseModel]] = {
    "action_disturbance": ActionDisturbanceParams,
    "observation_noise": ObservationNoiseParams,
}
