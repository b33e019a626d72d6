"""Episodes -> training samples of the Sentinel policy (one per env step).

An episode is anything with `obs` (T+1, 32), `actions` (T, 4) and `instruction` (str), and
optionally:

* `action_mask` (T,): 0 on actions not to imitate (EC-Gen's erroneous segment);
* `status` (T,) and `thoughts` (T strings or None): EC-Gen labels. The memory before and after
  each step follows from them by `envs.thoughts.apply_thought`; these rows are `supervised`
  (they train the monitor and the thoughts);
* `step_memory` (T strings) with `status`, and `self_labelled = True`: a SECL rollout, whose
  statuses and memories are the policy's own; only the action loss learns from them;
* `label_thoughts` (T strings or None) with `status`, `self_labelled = False`: a SECL rollout
  labelled from its states (`collect.state_labels`), supervised like EC-Gen's.

Sample t: state_t, the next `chunk` actions (padded past the end with mask 0), status_t, the
thought generated at t, and the memory before (M_{t-1}) and after (M_t) it. Memories and
thoughts are stored once in token tables and indexed per sample.
"""
from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch

from envs.thoughts import NORMAL, Memory, apply_thought
from sentinel.config import PolicyConfig
from sentinel.tokenizer import Tokenizer


@dataclass
class ChunkDataset:
    state: torch.Tensor        # (N, 32)
    instr: torch.Tensor        # (N, L)
    actions: torch.Tensor      # (N, chunk, 4)
    action_mask: torch.Tensor  # (N, chunk)
    status: torch.Tensor       # (N,) int64
    supervised: torch.Tensor   # (N,) float
    mem_in: torch.Tensor       # (N,) index into memories
    mem_out: torch.Tensor      # (N,) index into memories
    thought: torch.Tensor      # (N,) index into thoughts (0: none)
    memories: torch.Tensor     # (U, memory_len) token table
    thoughts: torch.Tensor     # (V, thought_len) token table, row 0 all <pad>
    advantage: torch.Tensor | None = None  # (N,) the row's episode advantage ('advantage' collection)
    episode: torch.Tensor | None = None    # (N,) index of the episode the row came from
    weight: torch.Tensor | None = None     # (N,) sampling weight (`balanced_by`); None: uniform

    def __len__(self) -> int:
        return self.state.shape[0]

    def batch(self, idx: torch.Tensor) -> dict[str, torch.Tensor]:
        return {"state": self.state[idx], "instr": self.instr[idx], "actions": self.actions[idx],
                "action_mask": self.action_mask[idx], "status": self.status[idx],
                "supervised": self.supervised[idx], "mem_in": self.memories[self.mem_in[idx]],
                "mem_out": self.memories[self.mem_out[idx]], "thought": self.thoughts[self.thought[idx]]}

    def subset(self, idx: torch.Tensor) -> ChunkDataset:
        """The rows `idx` (token tables shared)."""
        return ChunkDataset(self.state[idx], self.instr[idx], self.actions[idx], self.action_mask[idx].clone(),
                            self.status[idx], self.supervised[idx], self.mem_in[idx], self.mem_out[idx],
                            self.thought[idx], self.memories, self.thoughts,
                            None if self.advantage is None else self.advantage[idx],
                            None if self.episode is None else self.episode[idx],
                            None if self.weight is None else self.weight[idx])

    def concat(self, other: ChunkDataset) -> ChunkDataset:
        """These rows, then `other`'s (the same token tables)."""
        if other.memories is not self.memories or other.thoughts is not self.thoughts:
            raise ValueError("ChunkDataset.concat: the two datasets index different token tables")
        opt = lambda a, b: None if a is None else torch.cat([a, b])  # noqa: E731
        return ChunkDataset(*(torch.cat([getattr(self, f), getattr(other, f)]) for f in (
            "state", "instr", "actions", "action_mask", "status", "supervised", "mem_in", "mem_out", "thought")),
            self.memories, self.thoughts, opt(self.advantage, other.advantage), opt(self.episode, other.episode),
            opt(self.weight, other.weight))

    def sample(self, batch_size: int, generator: torch.Generator, groups: int | None = None) -> dict[str, torch.Tensor]:
        """A random batch. With `groups`, it is drawn as that many groups of rows sharing their
        memory M_{t-1}: an anchor row uniformly at random, then rows uniformly among those with
        the anchor's memory, so every slot is still uniform over the dataset while the batch
        holds few distinct memories (each distinct prefix costs one encoder pass). With `weight`,
        rows are drawn by it and `groups` is ignored."""
        return self.batch(self.sample_rows(batch_size, generator, groups))

    def sample_rows(self, batch_size: int, generator: torch.Generator, groups: int | None = None) -> torch.Tensor:
        """The row indices of `sample`'s batch."""
        if self.weight is not None:
            return weighted_rows(self.weight, batch_size, generator)
        if groups is None or groups >= batch_size:
            return torch.randint(len(self), (batch_size,), generator=generator)
        order, starts, counts = self._groups()
        anchors = self.mem_in[torch.randint(len(self), (groups,), generator=generator)]
        per = -(-batch_size // groups)
        offs = (torch.rand(groups, per, generator=generator) * counts[anchors, None]).long()
        return order[starts[anchors, None] + offs].flatten()[:batch_size]

    def _groups(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        if not hasattr(self, "_group_index"):
            order = torch.argsort(self.mem_in, stable=True)
            counts = torch.bincount(self.mem_in, minlength=self.memories.shape[0])
            starts = torch.cumsum(counts, 0) - counts
            self._group_index = (order, starts, counts)
        return self._group_index


def lagged_memory_rows(data: ChunkDataset, lag: int) -> ChunkDataset:
    """`data` plus, for every self-labelled row (a SECL rollout's: `supervised` 0) whose episode's
    memory changed before it, a copy of the row with the memory in effect before each of its last
    `lag` changes: the same state, status and actions under a memory that lags the state by 1..lag
    thoughts. The policy's reasoner sometimes does not move on (W_base's stacking failures hold
    'now : move above cube b' while cube A hovers above cube B), and the action expert, which
    conditions on the memory, then repeats the earlier subtask; these rows teach it what the
    success did in that state whatever the memory still says. Rows of one episode must be in time
    order (as `build_dataset` makes them); supervised rows (EC-Gen labels) get no copies."""
    if lag < 0:
        raise ValueError(f"train.memory_lag must be >= 0, got {lag}")
    if lag == 0 or len(data) == 0:
        return data
    if data.episode is None:
        raise ValueError("lagged_memory_rows: the dataset does not say which episode each row came from")
    src, mem = [], []
    history: list[int] = []
    episode = data.episode.tolist()
    for r, (ep, m, sup) in enumerate(zip(episode, data.mem_out.tolist(), data.supervised.tolist())):
        if r == 0 or ep != episode[r - 1]:
            history = []
        if not history or history[-1] != m:
            history.append(m)
        if sup:
            continue
        for k in range(1, min(lag, len(history) - 1) + 1):
            src.append(r)
            mem.append(history[-1 - k])
    if not src:
        return data
    extra = data.subset(torch.tensor(src))
    extra.mem_in = extra.mem_out = torch.tensor(mem)
    return data.concat(extra)


def balanced_by(group: torch.Tensor) -> torch.Tensor:
    """Row weights under which every group (e.g. a row's setting) is drawn equally often, its rows
    uniformly: 1 / (rows of the row's group)."""
    return 1.0 / torch.bincount(group)[group].double()


def weighted_rows(weight: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """`n` row indices drawn with replacement in proportion to `weight`."""
    return torch.multinomial(weight, n, replacement=True, generator=generator)


def step_labels(ep) -> tuple[np.ndarray, list[str | None], list[str], list[str], bool]:
    """(status, thoughts, memory before, memory after, supervised) per step of an episode."""
    T = len(ep.actions)
    status = getattr(ep, "status", None)
    if status is None:  # a plain demonstration: no labels
        empty = [""] * T
        return np.full(T, NORMAL, np.int64), [None] * T, empty, empty, False
    status = np.asarray(status, np.int64)
    if getattr(ep, "self_labelled", False):
        mem = list(ep.step_memory)
        return status, [None] * T, mem, mem, False
    labels = getattr(ep, "label_thoughts", None)  # a SECL rollout labelled from its states (`collect.state_labels`)
    thoughts = list(ep.thoughts if labels is None else labels)
    before, after, m = [], [], Memory()
    for s, th in zip(status.tolist(), thoughts):
        before.append(m.render())
        m = apply_thought(m, s, th)
        after.append(m.render())
    return status, thoughts, before, after, True


def build_dataset(episodes: Sequence, tokenizer: Tokenizer, cfg: PolicyConfig,
                  rows: str = "every_step") -> ChunkDataset:
    """Training rows of `episodes`; `rows='decisions'` keeps only the policy's decision steps
    (every `cfg.execute` steps from 0), each with the `execute` actions of that one sampled
    chunk (the later actions of the window, which another sample chose, are masked)."""
    if not episodes:
        raise ValueError("build_dataset: no episodes to train on")
    if rows not in ("every_step", "decisions"):
        raise ValueError(f"build_dataset: rows must be 'every_step' or 'decisions', got {rows!r}")
    chunk = cfg.chunk
    states, instrs, acts, masks, stats, sups, m_in, m_out, th_idx, advs = ([] for _ in range(10))
    memory_ids: dict[str, int] = {}
    thought_ids: dict[str | None, int] = {None: 0}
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
        status, thoughts, before, after, supervised = step_labels(ep)
        stats.append(status)
        advs.append(np.full(T, np.nan if getattr(ep, "advantage", None) is None else ep.advantage, np.float32))
        sups.append(np.full(T, float(supervised), np.float32))
        m_in.append([memory_ids.setdefault(m, len(memory_ids)) for m in before])
        m_out.append([memory_ids.setdefault(m, len(memory_ids)) for m in after])
        th_idx.append([thought_ids.setdefault(t, len(thought_ids)) if s != NORMAL else 0
                       for s, t in zip(status.tolist(), thoughts)])
    memories = torch.stack([tokenizer.fixed(m, cfg.memory_len) for m in memory_ids])
    thought_table = torch.stack([tokenizer.fixed(t or "", cfg.thought_len, eos=t is not None) for t in thought_ids])
    cat = lambda xs, dt: torch.from_numpy(np.concatenate([np.asarray(x, dt) for x in xs]))  # noqa: E731
    data = ChunkDataset(
        state=torch.from_numpy(np.concatenate(states)), instr=torch.cat(instrs),
        actions=torch.from_numpy(np.concatenate(acts)), action_mask=torch.from_numpy(np.concatenate(masks)),
        status=cat(stats, np.int64), supervised=cat(sups, np.float32),
        mem_in=cat(m_in, np.int64), mem_out=cat(m_out, np.int64), thought=cat(th_idx, np.int64),
        memories=memories, thoughts=thought_table,
    )
    data.episode = torch.cat([torch.full((len(ep.actions),), i, dtype=torch.long) for i, ep in enumerate(episodes)])
    adv = torch.from_numpy(np.concatenate(advs))
    if not torch.isnan(adv).all():
        if torch.isnan(adv).any():
            raise ValueError("build_dataset: some episodes carry an advantage and some do not")
        data.advantage = adv
    if rows == "decisions":
        t = torch.from_numpy(np.concatenate([np.arange(len(ep.actions)) for ep in episodes]))
        keep = (t % cfg.execute == 0).nonzero().flatten()
        data = data.subset(keep)
        data.action_mask[:, cfg.execute:] = 0
    return data


def vocabulary_texts(episodes: Sequence) -> list[str]:
    """Every thought of the episodes (for the tokenizer's vocabulary)."""
    out: dict[str, None] = {}
    for ep in episodes:
        for t in getattr(ep, "thoughts", None) or ():
            if t:
                out.setdefault(t, None)
    return list(out)


def arrays_digest(arrays: Mapping[str, np.ndarray]) -> str:
    """Content hash of named arrays: every element of each, with its name, dtype and shape (an
    `.npz` file opened with `np.load` is such a mapping). The round's dataset digest, which keys
    the cached adapter training; MLflow's own numpy digest reads only the first 10,000 elements of
    each array, so two collections that differ further on would share it and reuse one adapter."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        if a.dtype.hasobject:
            raise TypeError(f"arrays_digest: array {name!r} holds Python objects, which have no stable bytes")
        h.update(f"{name}\0{a.dtype.str}\0{a.shape}\0".encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]
