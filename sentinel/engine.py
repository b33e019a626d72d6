"""Compiled inference (`rollout.engine: compiled`): the controller's hot calls at fixed shapes.

A 0.8 M-parameter policy does a few MFLOP a call; eager PyTorch spends most of a call
dispatching small ops. `torch.compile` (inductor's CPU backend) fuses them, but recompiles for
every new shape, so each kernel here runs at one shape:

* `integrate`: the action expert's whole integration (`solver`, `steps`) and the clamp, with the
  rows padded to a bucket (the worker's K, or the next power of two above it);
* `decode`: one greedy decoding step of a thought (token embedding, every encoder layer over a
  key/value cache of `slots` positions, lm_head, argmax), with the rows padded to a bucket and the
  step's slot and position passed as tensors; a row that has ended keeps its place (its later
  tokens are dropped), so the shape never changes inside a thought.

The prefill of a thought, the encoder over a new memory and the monitor stay eager (their shapes
follow the memory). Padding rows are copies of row 0; no row's result depends on another's (row-
wise ops only), but fused kernels round differently from eager, so compiled and eager agree to
float64 rounding, not bit for bit: `bench.solvers --variants euler:2,euler:2,euler:2@compiled`
measures what that does to episodes beside the simulator's own A/A. Compilation happens at a
kernel's first call in a process (inductor caches the generated code on disk, so a later process
loads it); `compile_s` counts that time (`compile_seconds()`: all of a process's kernels). Compiled
code is never part of a checkpoint or a cache key: a kernel set is built per (policy object, K).
"""
from __future__ import annotations

import time
from typing import Literal

import torch
import torch.nn.functional as F

from sentinel.policy import SentinelPolicy
from sentinel.tokenizer import EOS

Engine = Literal["eager", "compiled"]
ENGINES = ("eager", "compiled")
_KERNELS: dict[tuple[int, int], tuple[SentinelPolicy, CompiledKernels]] = {}


def bucket(n: int, rows: int) -> int:
    """Rows a kernel runs at for a call of n rows: `rows` (the worker's K), or the next power of two."""
    return rows if n <= rows else 1 << (n - 1).bit_length()


def _pad_rows(x: torch.Tensor, b: int) -> torch.Tensor:
    return x if x.shape[0] == b else torch.cat([x, x[:1].expand(b - x.shape[0], *x.shape[1:])])


def compile_seconds() -> float:
    """Time this process's kernels spent compiling (or loading from inductor's cache) so far."""
    return sum(k.compile_s for _, k in _KERNELS.values())


def kernels_for(policy: SentinelPolicy, rows: int) -> CompiledKernels:
    """The compiled kernels of this policy object at K = rows (built once per process)."""
    key = (id(policy), rows)
    if key not in _KERNELS or _KERNELS[key][0] is not policy:
        _KERNELS[key] = (policy, CompiledKernels(policy, rows))
    return _KERNELS[key][1]


class CompiledKernels:
    """Fixed-shape compiled versions of `SentinelPolicy.integrate` and of the thought decoding loop
    (`sentinel.policy.decode_eager`), for one policy in its inference precision."""

    def __init__(self, policy: SentinelPolicy, rows: int):
        self.policy, self.rows = policy, rows
        cfg, enc = policy.cfg, policy.encoder
        self.heads, self.dh = cfg.n_heads, cfg.d_model // cfg.n_heads
        # prefix (instruction + memory) + state tokens + every thought position
        self.slots = enc.pos.shape[0] + cfg.state_tokens + enc.thought_pos.shape[0]
        self._integrate: dict[tuple[int, str], object] = {}
        self._step = torch.compile(self._decode_step, dynamic=False, fullgraph=True)
        self._seen: set[tuple] = set()
        self.compile_s = 0.0  # wall time of first calls at a new shape (tracing + compiling or loading)

    def _timed(self, key: tuple, fn, *args):
        if key in self._seen:
            return fn(*args)
        t0 = time.perf_counter()
        out = fn(*args)
        self.compile_s += time.perf_counter() - t0
        self._seen.add(key)
        return out

    # -- action sampling ------------------------------------------------------------------------
    def integrate(self, ctx: torch.Tensor, x: torch.Tensor, steps: int | None = None,
                  solver: str = "euler") -> torch.Tensor:
        """Same as `SentinelPolicy.integrate`."""
        steps = steps or self.policy.cfg.flow_steps
        if (steps, solver) not in self._integrate:
            expert = self.policy.expert

            def run(ctx_: torch.Tensor, x_: torch.Tensor) -> torch.Tensor:
                return expert.integrate(ctx_, x_, steps, solver).clamp(-1.0, 1.0)

            self._integrate[(steps, solver)] = torch.compile(run, dynamic=False, fullgraph=True)
        n, b = ctx.shape[0], bucket(ctx.shape[0], self.rows)
        out = self._timed(("integrate", steps, solver, b, ctx.dtype), self._integrate[(steps, solver)],
                          _pad_rows(ctx, b), _pad_rows(x, b))
        return out[:n]

    # -- thought decoding -----------------------------------------------------------------------
    def _decode_step(self, tok: torch.Tensor, pos: torch.Tensor, slot: torch.Tensor, allowed: torch.Tensor,
                     caches: list[tuple[torch.Tensor, torch.Tensor]]) -> torch.Tensor:
        """Feed token `tok` (B,) at thought position `pos` (1,): its k/v go to cache slot `slot` (1,)
        of every layer, it attends to the slots `allowed` (B, S) up to and including `slot`; the
        next greedy token (B,)."""
        enc, (b, s) = self.policy.encoder, allowed.shape
        h, dh = self.heads, self.dh
        x = enc.tok(tok)[:, None] + enc.thought_pos.index_select(0, pos)
        ok = allowed & (torch.arange(s) <= slot)
        bias = torch.zeros(b, s, dtype=x.dtype).masked_fill(~ok, float("-inf")).repeat_interleave(h, 0)[:, None]
        for blk, (keys, vals) in zip(enc.blocks, caches):
            q, k, v = blk.qkv(blk.ln1(x)).view(b, 3, h, dh).unbind(1)
            keys.index_copy_(2, slot, k[:, :, None])
            vals.index_copy_(2, slot, v[:, :, None])
            scores = torch.baddbmm(bias, q.reshape(b * h, 1, dh), keys.flatten(0, 1).transpose(1, 2), alpha=dh ** -0.5)
            att = torch.bmm(scores.softmax(-1), vals.flatten(0, 1))
            x = x + blk.proj(att.view(b, 1, -1))
            x = x + blk.fc2(F.gelu(blk.fc1(blk.ln2(x))))
        return self.policy.lm_head(enc.ln(x[:, 0])).argmax(-1)

    def decode(self, policy: SentinelPolicy, h: torch.Tensor, kv: list[tuple[torch.Tensor, torch.Tensor]],
               prefix_pad: torch.Tensor, pos: int, forced: torch.Tensor) -> tuple[torch.Tensor, int]:
        """A `sentinel.policy.Decoder`: the same tokens as `decode_eager` (to float64 rounding)."""
        if policy is not self.policy:
            raise ValueError("CompiledKernels.decode: called with another policy than it was built for")
        (n, n_known), max_new = forced.shape, policy.cfg.thought_len
        toks = torch.full((n, max_new), EOS, dtype=torch.long)
        toks[:, :n_known] = forced
        if n_known >= max_new:
            return toks, n_known
        b, n0 = bucket(n, self.rows), kv[0][0].shape[2]
        if n0 + max_new - n_known > self.slots:
            raise ValueError(f"CompiledKernels.decode: {n0} cached positions + {max_new - n_known} new ones "
                             f"exceed the cache's {self.slots} slots")
        caches = []
        for k, v in kv:
            keys = k.new_zeros(b, self.heads, self.slots, self.dh)
            vals = torch.zeros_like(keys)
            keys[:n, :, :n0], vals[:n, :, :n0] = k, v
            keys[n:, :, :n0], vals[n:, :, :n0] = k[:1], v[:1]
            caches.append((keys, vals))
        allowed = torch.ones(b, self.slots, dtype=torch.bool)
        allowed[:n, : prefix_pad.shape[1]] = ~prefix_pad
        allowed[n:, : prefix_pad.shape[1]] = ~prefix_pad[:1]
        nxt = policy.lm_head(h).argmax(-1)
        done = torch.zeros(n, dtype=torch.bool)
        limit = policy.encoder.thought_pos.shape[0]
        steps = n_known
        for i in range(n_known, max_new):
            toks[:, i] = torch.where(done, EOS, nxt)  # a row that has ended keeps <eos>
            steps = i + 1
            done |= nxt == EOS
            if bool(done.all()) or pos + i >= limit:
                break
            fed = _pad_rows(toks[:, i].contiguous(), b)
            slot, at = torch.tensor([n0 + i - n_known]), torch.tensor([pos + i])
            nxt = self._timed(("decode", b, h.dtype), self._step, fed, at, slot, allowed, caches)[:n]
        return toks, steps
