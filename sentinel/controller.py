"""Sentinel inference (paper Algorithm 1) as a controller of N env rows at once.

At each policy call of a row (every `execute` env steps, when the executed part of its last
action chunk is used up), for all rows that need one, in one batched pass:

1. K_t, V_t <- E_vlm(state, instruction, M_{t-1})          (prefix k/v cached per memory)
2. S_t <- E_sm([MONITOR], K_t, V_t)                        ('token' monitor: the encoder's token)
3. S_t = Initial / New-subtask / Error: generate a thought token by token, M_t = apply_thought,
   re-encode the rows whose memory text M_t changed (a row whose thought left its memory as it
   was keeps its features: the same encoding);  S_t = Normal: M_t = M_{t-1}, no tokens generated
4. A_t <- E_act(state, instruction, S_t, M_t): an action chunk, `execute` of it run

`reasoning='never'` skips 2-3 (base policy, empty memory); `'always'` calls the policy at every
env step and thinks every time (ECoT-style): on Normal it regenerates the task plan without
applying it (the cost of re-reasoning, memory kept).

Rows are independent: each has its own sampler generator (`reset(seeds)`), memory, action queue
and step counter, and `act(state, rows)` serves any subset of them (envs that finished leave
the batch). With `precision='float64'` (the default) the policy runs in double precision and
its actions are rounded to float32 for the simulator, so a row's actions do not depend on
which other rows share its batch (float32 matrix products differ in the last bits with the
batch size, and contact physics amplifies that into different episodes).

`thought_reuse=True` is an option beside Algorithm 1: a row whose status repeats the status of
its last thought, with its memory unchanged since that thought, re-applies that thought instead
of generating it again (counted in `reused`). `repeats` counts generated thoughts equal to the
row's previous thought for the same status, which is what the option saves.

Thoughts are decoded with drafts (`drafts=True`, the default; Algorithm 1 unchanged): the
row's last thought for the same status (or, for a row with none yet, the last one any row of
this controller generated for that status, in this or an earlier episode) is checked in one
teacher-forced pass, and only what it gets wrong is decoded token by token
(`SentinelPolicy.generate_thought`). Greedy decoding is deterministic, so the thoughts are the
ones decoding without drafts gives, whatever the draft.

`stale_errors=K` (0: off, Algorithm 1 as the paper gives it) guards against a reflection that
repeats itself: a row whose status is Error at K policy calls in a row, each leaving its memory as
it was (the thought restates the correction already in memory), enters its next call with an
empty memory, so it re-plans (counted in `cleared`). Without it a row can flag the same
stale error to the end of its episode, the action expert conditioned on the same "back off" memory
all along (stacking, docs/concepts.md).

`engine='compiled'` runs action sampling and the token-by-token thought decoding as fixed-shape
`torch.compile` kernels (`sentinel.engine`) at `batch_rows` rows (the K a worker steps; default:
the rows of the first `reset`); the same function to float64 rounding.
"""
from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from envs.thoughts import ERROR, INITIAL, NORMAL, STATUSES, Memory, apply_thought
from sentinel.attention import Prefix
from sentinel.config import PolicyConfig
from sentinel.engine import ENGINES, Engine, kernels_for
from sentinel.policy import SentinelPolicy, core_policy

Precision = Literal["float32", "float64"]
_DOUBLE: dict[int, tuple[SentinelPolicy, SentinelPolicy]] = {}  # id(policy) -> (policy, float64 copy)


@dataclass(frozen=True)
class ThoughtRecord:
    step: int
    env: int
    status: str
    thought: str
    memory: str

    def line(self) -> str:
        return f"step {self.step:3d} [{self.status}] {self.thought}"


def inference_policy(policy: SentinelPolicy, precision: Precision) -> SentinelPolicy:
    """The policy in the given precision (a float64 copy is made once per policy object)."""
    if precision == "float32" or (precision == "float64" and policy.state_mean.dtype == torch.float64):
        return policy
    if precision != "float64":
        raise ValueError(f"precision must be 'float32' or 'float64', got {precision!r}")
    key = id(policy)
    if key not in _DOUBLE or _DOUBLE[key][0] is not policy:
        _DOUBLE[key] = (policy, copy.deepcopy(policy).double().eval())
    return _DOUBLE[key][1]


class SentinelController:
    """Steps a Sentinel policy in N env rows; seeded per row (`reset(seeds)`): same model, env
    seed and sampler seed -> same actions and thoughts, whatever else is in the batch."""

    full_reencode = False  # True: re-encode every row after a thought (the reference the tests compare with)

    def __init__(self, policy: nn.Module, cfg: PolicyConfig, instruction: str, temperature: float = 1.0,
                 reasoning: str | None = None, precision: Precision = "float64", thought_reuse: bool = False,
                 drafts: bool = True, stale_errors: int = 0, flow_steps: int | None = None,
                 solver: str = "euler", engine: Engine = "eager", batch_rows: int | None = None):
        if stale_errors < 0:
            raise ValueError(f"stale_errors must be >= 0 (0: off), got {stale_errors}")
        self.stale_errors = stale_errors
        self.flow_steps, self.solver = flow_steps, solver  # the action expert's integration (None: the policy's)
        self.policy: SentinelPolicy = inference_policy(core_policy(policy), precision)
        if engine not in ENGINES:
            raise ValueError(f"engine must be one of {', '.join(ENGINES)}, got {engine!r}")
        self.engine, self.kernels, self.batch_rows = engine, None, batch_rows
        self.use_drafts = drafts
        self.dtype = torch.float64 if precision == "float64" else torch.float32
        self.cfg, self.temperature, self.thought_reuse = cfg, temperature, thought_reuse
        self.reasoning = reasoning or cfg.reasoning
        if self.reasoning not in ("on_demand", "never", "always"):
            raise ValueError(f"reasoning must be 'on_demand', 'never' or 'always', got {self.reasoning!r}")
        self.instr = self.policy.tokenizer.batch([instruction])
        self._prefix_cache: dict[str, list[Prefix]] = {}
        self.shared_drafts: dict[int, list[int]] = {}  # status -> the last thought of any row, kept across episodes
        self.reset(0)

    def reset(self, seeds: int | Sequence[int]) -> None:
        """Start new episodes: one row per sampler seed (an int: one row)."""
        seeds = [seeds] if isinstance(seeds, int) else list(seeds)
        n = len(seeds)
        self.generators = [torch.Generator().manual_seed(int(s)) for s in seeds]
        self.memories: list[Memory] = [Memory() for _ in range(n)]
        self.queue = torch.zeros(n, self.cfg.execute, 4)
        self.left = torch.zeros(n, dtype=torch.long)       # actions left in each row's queue
        self.t = torch.zeros(n, dtype=torch.long)          # env steps taken by each row
        self.status = torch.full((n,), NORMAL, dtype=torch.long)
        self.last_thought: list[tuple[int, str, str] | None] = [None] * n  # (status, thought, memory after)
        self.drafts: list[dict[int, list[int]]] = [{} for _ in range(n)]  # row -> status -> last thought's ids
        self.log: list[ThoughtRecord] = []
        self.calls = self.reasoning_calls = self.thought_tokens = 0
        self.thinking_rows = self.repeats = self.reused = self.reencoded_rows = self.cleared = 0
        self.stale = [0] * n  # each row's policy calls in a row with an Error that left its memory as it was
        self._rows = torch.arange(n)
        if self.engine == "compiled":  # fixed-shape kernels at K rows (built once per process and K)
            self.kernels = kernels_for(self.policy, self.batch_rows or n)

    def reseed(self, row: int, seed: int) -> None:
        """Draw row `row`'s sampler noise from a new generator from here on (a branch of its episode:
        memory, status and queued actions kept)."""
        self.generators[row] = torch.Generator().manual_seed(int(seed))

    # per env step, what the executed action of each row served by the last `act` was conditioned on
    @property
    def step_status(self) -> list[int]:
        return [int(s) for s in self.status[self._rows]]

    @property
    def step_memory(self) -> list[str]:
        return [self.memories[int(r)].render() for r in self._rows]

    def act(self, state: torch.Tensor, rows: torch.Tensor | Sequence[int] | None = None) -> torch.Tensor:
        """state (len(rows), 32) of the given rows (default: all) -> their actions (len(rows), 4)."""
        rows = torch.arange(len(self.memories)) if rows is None else torch.as_tensor(rows, dtype=torch.long)
        if state.shape[0] != len(rows):
            raise ValueError(f"act: state has {state.shape[0]} rows, rows names {len(rows)}")
        self._rows = rows
        need = self.left[rows] == 0 if self.reasoning != "always" else torch.ones(len(rows), dtype=torch.bool)
        if bool(need.any()):
            sel = need.nonzero().flatten()
            with torch.inference_mode():
                chunk = self.call(state[sel], rows[sel])
            self.queue[rows[sel]] = chunk[:, : self.cfg.execute]
            self.left[rows[sel]] = self.cfg.execute
        action = self.queue[rows, self.cfg.execute - self.left[rows]]
        self.left[rows] -= 1
        self.t[rows] += 1
        return action

    # -- encoding with a per-memory prefix cache ----------------------------------------------
    def _prefix(self, text: str) -> list[Prefix]:
        if text not in self._prefix_cache:
            if len(self._prefix_cache) > 256:
                self._prefix_cache.clear()
            mem = self.policy.tokenizer.fixed(text, self.cfg.memory_len)[None]
            self._prefix_cache[text] = self.policy.encoder.prefix(self.policy.prefix_tokens(self.instr, mem))
        return self._prefix_cache[text]

    def _encode(self, state: torch.Tensor, rows: torch.Tensor):
        texts = [self.memories[int(r)].render() for r in rows]
        uniq = list(dict.fromkeys(texts))
        per = [self._prefix(u) for u in uniq]
        if len(per) == 1:
            prefix_kv = per[0]
        else:  # distinct memories have prefixes of different lengths: pad (masked, so exact)
            longest = max(p[0].k.shape[2] for p in per)
            prefix_kv = [Prefix(
                torch.cat([F.pad(p[layer].k, (0, 0, 0, longest - p[layer].k.shape[2])) for p in per]),
                torch.cat([F.pad(p[layer].v, (0, 0, 0, longest - p[layer].v.shape[2])) for p in per]),
                torch.cat([F.pad(p[layer].pad, (0, longest - p[layer].pad.shape[1]), value=True) for p in per]))
                for layer in range(len(per[0]))]
        inverse = torch.tensor([uniq.index(t) for t in texts])
        return self.policy.encode_with(state, prefix_kv, inverse)

    # -- one policy call for the rows that need a chunk -----------------------------------------
    def call(self, state: torch.Tensor, rows: torch.Tensor | None = None) -> torch.Tensor:
        """One policy call for `rows` (default: all) -> their action chunks (n, chunk, 4), float32."""
        self.calls += 1
        n = state.shape[0]
        rows = torch.arange(n) if rows is None else rows
        state = state.to(self.dtype)
        entering = self._stale_memories(rows) if self.stale_errors else None
        feats, context = self._encode(state, rows)
        if self.reasoning == "never":
            status = torch.full((n,), NORMAL, dtype=torch.long)
        else:
            status = self.status_logits(context).argmax(-1)
        think = status != NORMAL if self.reasoning == "on_demand" else torch.full((n,), self.reasoning == "always")
        if self.thought_reuse and self.reasoning == "on_demand":
            think &= ~self._reuse(status, rows)
        if bool(think.any()):
            sel = think.nonzero().flatten()
            # 'always' on a Normal step: re-reason from scratch (the plan), memory kept
            gen_status = torch.where(status[sel] == NORMAL, torch.full_like(status[sel], INITIAL), status[sel])
            drafts = [self.drafts[int(rows[i])].get(int(g), self.shared_drafts.get(int(g)))
                      for i, g in zip(sel.tolist(), gen_status.tolist())] if self.use_drafts else None
            ids = self.policy.generate_thought([c.rows(sel) for c in context], gen_status, drafts,
                                               decoder=self.kernels.decode if self.kernels else None)
            self.reasoning_calls += 1
            changed, applied = [], False  # rows whose memory text the thought changed: only they are re-encoded
            for i, tok, g in zip(sel.tolist(), ids, gen_status.tolist()):
                r, s = int(rows[i]), int(status[i])
                self.drafts[r][g] = self.shared_drafts[g] = tok
                text = self.policy.tokenizer.decode(tok)
                self.thought_tokens += len(tok) + 1
                self.thinking_rows += 1
                last = self.last_thought[r]
                self.repeats += last is not None and last[0] == s and last[1] == text
                if s != NORMAL:
                    before = self.memories[r].render()
                    self.memories[r] = apply_thought(self.memories[r], s, text)
                    self.last_thought[r] = (s, text, self.memories[r].render())
                    applied = True
                    if self.last_thought[r][2] != before:
                        changed.append(i)
                self.log.append(ThoughtRecord(int(self.t[r]), r, STATUSES[s], text, self.memories[r].render()))
            if self.full_reencode:  # the reference: every thinking call re-encodes all rows
                changed = list(range(n)) if applied else []
            if changed:  # a row whose memory is unchanged keeps its features (the same encoding)
                moved = torch.tensor(changed)
                feats = feats.clone()
                feats[moved] = self._encode(state[moved], rows[moved])[0]
                self.reencoded_rows += len(changed)
        self.status[rows] = status
        if entering is not None:
            self._mark_stale(status, rows, entering)
        noise = torch.stack([torch.randn((self.cfg.chunk, 4), generator=self.generators[int(r)]) for r in rows])
        ctx = self.policy.act_context(feats, status)
        integrate = self.kernels.integrate if self.kernels else self.policy.integrate
        return integrate(ctx, (self.temperature * noise).to(self.dtype), self.flow_steps, self.solver).float()

    def status_logits(self, context) -> torch.Tensor:
        """The status monitor's logits for the rows of `context` (what a subclass changes to probe the
        monitor, e.g. bench.anatomy's `--new-subtask-bias`)."""
        return self.policy.status_logits(context)

    def _stale_memories(self, rows: torch.Tensor) -> list[str]:
        """`stale_errors`: empty the memory of the rows marked stale by their last call (so this call
        re-plans); the memories the rows enter this call with."""
        for r in rows.tolist():
            if self.stale[r] >= self.stale_errors:
                self.memories[r], self.stale[r], self.last_thought[r] = Memory(), 0, None
                self.cleared += 1
                self.log.append(ThoughtRecord(int(self.t[r]), r, STATUSES[ERROR], "(stale error: memory cleared)", ""))
        return [self.memories[r].render() for r in rows.tolist()]

    def _mark_stale(self, status: torch.Tensor, rows: torch.Tensor, entering: list[str]) -> None:
        """Count each row's calls in a row whose Error left its memory as it entered the call; at
        `stale_errors` the next call empties it (not this one: this call's chunk, and the memory
        recorded for its steps, are the stale memory's)."""
        for i, r in enumerate(rows.tolist()):
            same = int(status[i]) == ERROR and self.memories[r].render() == entering[i]
            self.stale[r] = self.stale[r] + 1 if same else 0

    def _reuse(self, status: torch.Tensor, rows: torch.Tensor) -> torch.Tensor:
        """Rows whose status repeats their last thought's, memory unchanged since: re-apply it."""
        hit = torch.zeros(len(rows), dtype=torch.bool)
        for i, r in enumerate(rows.tolist()):
            last, s = self.last_thought[r], int(status[i])
            if s != NORMAL and last is not None and last[0] == s and last[2] == self.memories[r].render():
                self.memories[r] = apply_thought(self.memories[r], s, last[1])
                self.reused += 1
                self.log.append(ThoughtRecord(int(self.t[r]), r, STATUSES[s], last[1] + " (reused)",
                                              self.memories[r].render()))
                hit[i] = True
        return hit
