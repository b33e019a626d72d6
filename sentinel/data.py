"""Episodes -> (state, instruction, action chunk, mask) training samples.

An episode is anything with `obs` (T+1, 32), `actions` (T, 4) and `instruction` (str), e.g.
`envs.demos.Episode` or a policy rollout kept by the collect stage. Each step t gives one
sample: the state at t and the next `chunk` actions, padded past the episode's end with
mask 0 so the flow loss ignores the padding. `action_mask` per step (1 = learn from it) lets
a caller mask actions it must not imitate.
"""
from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from sentinel.tokenizer import Tokenizer


@dataclass
class ChunkDataset:
    state: torch.Tensor        # (N, 32)
    instr: torch.Tensor        # (N, L)
    actions: torch.Tensor      # (N, chunk, 4)
    action_mask: torch.Tensor  # (N, chunk)

    def __len__(self) -> int:
        return self.state.shape[0]

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"state": self.state[idx], "instr": self.instr[idx],
                "actions": self.actions[idx], "action_mask": self.action_mask[idx]}

    def sample(self, batch_size: int, generator: torch.Generator) -> dict[str, torch.Tensor]:
        return self.batch(torch.randint(len(self), (batch_size,), generator=generator))


def build_dataset(episodes: Sequence, tokenizer: Tokenizer, chunk: int) -> ChunkDataset:
    if not episodes:
        raise ValueError("build_dataset: no episodes to train on")
    states, instrs, acts, masks = [], [], [], []
    instr_cache: dict[str, torch.Tensor] = {}
    for ep in episodes:
        obs, a = np.asarray(ep.obs, np.float32), np.asarray(ep.actions, np.float32)
        T = a.shape[0]
        if obs.shape[0] < T:
            raise ValueError(f"episode has {obs.shape[0]} observations for {T} actions")
        given = getattr(ep, "action_mask", None)
        step_mask = np.ones(T, np.float32) if given is None else np.asarray(given, np.float32)
        pad_a = np.concatenate([a, np.repeat(a[-1:], chunk, 0)], 0)
        pad_m = np.concatenate([step_mask, np.zeros(chunk, np.float32)], 0)
        win = np.arange(T)[:, None] + np.arange(chunk)[None]
        states.append(obs[:T])
        acts.append(pad_a[win])
        masks.append(pad_m[win])
        if ep.instruction not in instr_cache:
            instr_cache[ep.instruction] = tokenizer.batch([ep.instruction])[0]
        instrs.append(instr_cache[ep.instruction].expand(T, -1))
    return ChunkDataset(
        state=torch.from_numpy(np.concatenate(states)),
        instr=torch.cat(instrs),
        actions=torch.from_numpy(np.concatenate(acts)),
        action_mask=torch.from_numpy(np.concatenate(masks)),
    )


def episodes_digest(episodes: Sequence) -> str:
    """Content hash of a list of episodes (what MLflow's dataset digest records)."""
    h = hashlib.sha256()
    for ep in episodes:
        h.update(np.ascontiguousarray(ep.obs, np.float32).tobytes())
        h.update(np.ascontiguousarray(ep.actions, np.float32).tobytes())
        h.update(ep.instruction.encode())
    return h.hexdigest()[:16]
