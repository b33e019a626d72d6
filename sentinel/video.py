"""A rollout video: one seeded episode of a policy, through the same controller and rollout loop
as evaluation, with the task's human-view camera rendered every `every`-th env step to an MP4.

The env is built for the videos (the models of one setting share it, in order), not taken from the
evaluation pool, so a video's outcome can differ from that seed's evaluated outcome as an A/A
pair can (0.4% of pairs); the caption carries the video's own outcome.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import gymnasium as gym
import numpy as np

from envs.factory import make_env
from envs.settings import Setting
from sentinel.config import RolloutConfig


class FrameGrabber(gym.Wrapper):
    """Keeps `env.render()` after reset and after every `every`-th step, as HxWx3 uint8 frames."""

    def __init__(self, env: gym.Env, every: int = 1):
        super().__init__(env)
        self.every, self.frames, self._t = every, [], 0

    def _grab(self) -> None:
        img = self.env.render()
        img = img.cpu().numpy() if hasattr(img, "cpu") else np.asarray(img)
        self.frames.append(img.reshape(-1, *img.shape[-3:])[0].astype(np.uint8))

    def reset(self, **kwargs):
        out = self.env.reset(**kwargs)
        self.frames, self._t = [], 0
        self._grab()
        return out

    def step(self, action):
        out = self.env.step(action)
        self._t += 1
        if self._t % self.every == 0:
            self._grab()
        return out


@dataclass
class Video:
    setting: str
    seed: int
    success: bool
    steps: int
    frames: int
    seconds: float
    mp4: bytes


def record(checkpoints: list[str | Path], setting: Setting, seed: int, rollout: RolloutConfig | None = None,
           size: int = 160, every: int = 2, fps: int = 10) -> list[Video]:
    """One episode of each policy in `checkpoints` on env seed `seed`, each an H.264 MP4, in one
    rendering env (building it is most of the cost: about 10 s on these CPUs, a frame is ~0.1 s)."""
    from sentinel import workers
    from sentinel.rollout import run_episodes

    rollout = rollout or RolloutConfig()
    env = FrameGrabber(make_env(setting, backend="cpu", render_size=size), every)
    out = []
    try:
        for ckpt in checkpoints:
            t0 = time.perf_counter()
            policy = workers.deployed_policy(ckpt)
            (roll,) = run_episodes([env], workers.controller(policy, setting, rollout), setting, [seed])
            frames = np.stack(env.frames)
            out.append(Video(setting.name, seed, bool(roll.success), int(roll.steps), len(frames),
                             time.perf_counter() - t0, _encode(frames, fps)))
    finally:
        env.close()
    return out


def _encode(frames: np.ndarray, fps: int) -> bytes:
    """H.264 (yuv420p, what browsers play) through imageio-ffmpeg's bundled ffmpeg."""
    import subprocess

    import imageio_ffmpeg

    h, w = frames.shape[1:3]
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-loglevel", "error", "-f", "rawvideo", "-pix_fmt", "rgb24",
           "-s", f"{w}x{h}", "-r", str(fps), "-i", "-", "-c:v", "libx264", "-pix_fmt", "yuv420p",
           "-movflags", "+faststart+frag_keyframe+empty_moov", "-f", "mp4", "-"]
    out = subprocess.run(cmd, input=np.ascontiguousarray(frames).tobytes(), capture_output=True, check=True)
    return out.stdout
