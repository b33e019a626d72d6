r"""Compact Sentinel-style multi-task policy: an encoder expert and a flow-matching action expert.

    instruction words            state vector (32)
          |                       split into `state_tokens` groups
    [token emb + pos]            [linear per group + pos]
           \_______________  ______________/
                           \/
          E_vlm: pre-norm transformer blocks   (qkv, proj, fc1, fc2)
          block-causal: instruction tokens form a prefix (cached k/v);
          state tokens attend to the prefix and to each other
                           |
             mean over state tokens -> context c (d_model)
                           |
    x_t (noisy action chunk, chunk x 4), t -> E_act: residual MLP (lin, head)
                           |
                 velocity v(x_t, t | c)  -- Euler-integrated t: 0 -> 1 (PI0-style)

The encoder is the stand-in for PI0's VLM expert (it would be PaliGemma on a GPU), the action
expert for PI0's Gemma action expert. Training: rectified-flow matching,
x_t = (1 - t) * noise + t * action, target v = action - noise, masked MSE. A later issue adds
the status monitor (cross-attending to the encoder's keys/values) and the thought memory.
All linear layers are plain `nn.Linear` so PEFT's LoRA can wrap them by name.
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from sentinel.config import PolicyConfig
from sentinel.tokenizer import PAD, Tokenizer

STATE_DIM = 32
ACTION_DIM = 4


class Block(nn.Module):
    """Pre-norm transformer block with explicit linear layers (LoRA-friendly).

    `forward(x, key_pad, prefix)`: tokens x attend to themselves and, if given, to a prefix's
    cached keys/values (prefix = (k, v, key_pad)); returns the new x and x's own (k, v).
    """

    def __init__(self, d: int, n_heads: int, ff_mult: int = 4):
        super().__init__()
        self.n_heads = n_heads
        self.ln1 = nn.LayerNorm(d)
        self.qkv = nn.Linear(d, 3 * d)
        self.proj = nn.Linear(d, d)
        self.ln2 = nn.LayerNorm(d)
        self.fc1 = nn.Linear(d, ff_mult * d)
        self.fc2 = nn.Linear(ff_mult * d, d)

    def forward(self, x: torch.Tensor, key_pad: torch.Tensor,
                prefix: tuple[torch.Tensor, torch.Tensor, torch.Tensor] | None = None):
        b, n, d = x.shape
        q, k, v = (t.transpose(1, 2) for t in self.qkv(self.ln1(x)).view(b, n, 3, self.n_heads, d // self.n_heads)
                   .unbind(2))
        keys, vals, pad = k, v, key_pad
        if prefix is not None:
            keys, vals, pad = torch.cat([prefix[0], k], 2), torch.cat([prefix[1], v], 2), torch.cat([prefix[2], key_pad], 1)
        att = F.scaled_dot_product_attention(q, keys, vals, attn_mask=~pad[:, None, None, :])
        x = x + self.proj(att.transpose(1, 2).reshape(b, n, d))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x)))), (k, v)


class Encoder(nn.Module):
    """E_vlm with PI0's block-causal structure: instruction tokens (the prefix) attend among
    themselves; state tokens attend to the prefix's cached keys/values and to each other.

    The prefix does not depend on the state, so it is encoded once per distinct instruction in a
    batch (exact, and what makes CPU training cheap); `kv_cache` holds its per-layer (k, v).
    """

    def __init__(self, cfg: PolicyConfig, vocab_size: int, max_len: int):
        super().__init__()
        d, self.k = cfg.d_model, cfg.state_tokens
        self.group = math.ceil(STATE_DIM / self.k)
        self.tok = nn.Embedding(vocab_size, d, padding_idx=PAD)
        self.state_in = nn.Linear(self.group, d)
        self.pos = nn.Parameter(torch.zeros(max_len, d))
        self.state_pos = nn.Parameter(torch.zeros(self.k, d))
        self.blocks = nn.ModuleList(Block(d, cfg.n_heads, cfg.ff_mult) for _ in range(cfg.n_layers))
        self.ln = nn.LayerNorm(d)
        nn.init.normal_(self.pos, std=0.02)
        nn.init.normal_(self.state_pos, std=0.02)

    def prefix(self, instr: torch.Tensor) -> tuple[list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor]:
        """Per-layer (k, v) of the instruction tokens, and their padding mask."""
        x, pad = self.tok(instr) + self.pos[: instr.shape[1]], instr == PAD
        cache = []
        for blk in self.blocks:
            x, kv = blk(x, pad)
            cache.append(kv)
        return cache, pad

    def forward(self, state: torch.Tensor, instr: torch.Tensor, prefix=None) -> torch.Tensor:
        """(B, 32), (B, L) -> state-token features (B, state_tokens, d). `prefix`: a cached
        `self.prefix(instr[:1])` when every row has the same instruction (inference)."""
        b = state.shape[0]
        if prefix is None:
            uniq, inverse = torch.unique(instr, dim=0, return_inverse=True)
            cache, pad = self.prefix(uniq)
        else:
            (cache, pad), inverse = prefix, torch.zeros(b, dtype=torch.long)
        s = self.state_in(F.pad(state, (0, self.group * self.k - STATE_DIM)).view(b, self.k, self.group))
        s = s + self.state_pos
        s_pad = torch.zeros(b, self.k, dtype=torch.bool)
        for blk, (k, v) in zip(self.blocks, cache):
            s, _ = blk(s, s_pad, prefix=(k[inverse], v[inverse], pad[inverse]))
        return self.ln(s)


class ResidualLinear(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.lin = nn.Linear(d, d)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + F.silu(self.lin(self.norm(h)))


def time_embedding(t: torch.Tensor, dim: int = 32) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=torch.float32) / half)
    ang = t[:, None] * freqs[None] * 2 * math.pi
    return torch.cat([ang.sin(), ang.cos()], dim=-1)


class ActionExpert(nn.Module):
    """E_act: velocity field over a flattened action chunk, conditioned on the context."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        self.flat = cfg.chunk * ACTION_DIM
        self.inp = nn.Linear(cfg.d_model + self.flat + 32, cfg.expert_hidden)
        self.blocks = nn.ModuleList(ResidualLinear(cfg.expert_hidden) for _ in range(cfg.expert_layers))
        self.head = nn.Linear(cfg.expert_hidden, self.flat)

    def forward(self, ctx: torch.Tensor, x_t: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        return self._rest(self.inp(torch.cat([ctx, x_t.flatten(1), time_embedding(t)], dim=-1)), x_t)

    def _rest(self, h: torch.Tensor, x_t: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            h = blk(h)
        return self.head(h).view_as(x_t)

    def integrate(self, ctx: torch.Tensor, x: torch.Tensor, steps: int) -> torch.Tensor:
        """Euler integration t: 0 -> 1. With a plain (merged) input layer, the context and time
        parts of its matmul are computed once instead of at every step (same function)."""
        dt = 1.0 / steps
        ts = torch.arange(steps, dtype=torch.float32) * dt
        if type(self.inp) is not nn.Linear:  # LoRA-wrapped during training: the generic path
            for t in ts:
                x = x + dt * self(ctx, x, t.expand(x.shape[0]))
            return x
        d = ctx.shape[1]
        w, b = self.inp.weight, self.inp.bias
        w_ctx, w_x, w_t = w[:, :d], w[:, d:d + self.flat], w[:, d + self.flat:]
        base = F.linear(ctx, w_ctx, b)
        t_parts = F.linear(time_embedding(ts), w_t)
        for i in range(steps):
            h = base + F.linear(x.flatten(1), w_x) + t_parts[i]
            x = x + dt * self._rest(h, x)
        return x


class SentinelPolicy(nn.Module):
    """forward(batch) -> (loss, loss_dict); sample(state, instr) -> action chunk (B, chunk, 4)."""

    def __init__(self, cfg: PolicyConfig, tokenizer: Tokenizer):
        super().__init__()
        self.cfg, self.tokenizer = cfg, tokenizer
        self.encoder = Encoder(cfg, len(tokenizer.vocab), tokenizer.max_len)
        self.expert = ActionExpert(cfg)
        self.register_buffer("state_mean", torch.zeros(STATE_DIM))
        self.register_buffer("state_std", torch.ones(STATE_DIM))

    def set_normalisation(self, states: torch.Tensor) -> None:
        self.state_mean.copy_(states.mean(0))
        self.state_std.copy_(states.std(0).clamp_min(1e-3))

    def context(self, state: torch.Tensor, instr: torch.Tensor, prefix=None) -> torch.Tensor:
        return self.encoder((state - self.state_mean) / self.state_std, instr, prefix).mean(1)

    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: state (B,32), instr (B,L), actions (B,chunk,4), action_mask (B,chunk) in {0,1}."""
        actions, mask = batch["actions"], batch["action_mask"]
        ctx = self.context(batch["state"], batch["instr"])
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0])
        x_t = (1 - t)[:, None, None] * noise + t[:, None, None] * actions
        err = (self.expert(ctx, x_t, t) - (actions - noise)).pow(2).mean(-1)
        loss = (err * mask).sum() / mask.sum().clamp_min(1.0)
        return loss, {"flow_loss": float(loss.detach())}

    @torch.inference_mode()
    def sample(
        self,
        state: torch.Tensor,
        instr: torch.Tensor,
        generator: torch.Generator | None = None,
        temperature: float = 1.0,
        prefix=None,
    ) -> torch.Tensor:
        """Euler integration of the velocity field from scaled noise; returns (B, chunk, 4) in [-1, 1].
        `prefix`: the instruction's cached keys/values (`encoder.prefix`), reused across calls."""
        ctx = self.context(state, instr, prefix)
        x = temperature * torch.randn((state.shape[0], self.cfg.chunk, ACTION_DIM), generator=generator)
        return self.expert.integrate(ctx, x, self.cfg.flow_steps).clamp(-1.0, 1.0)


class ChunkedController:
    """Steps a policy in an environment: samples a chunk, executes `execute` actions, re-plans.

    Seeded per episode (`reset(seed)`), so an evaluation is reproducible: same model, same env
    seed, same sampler seed -> same actions.
    """

    def __init__(self, policy: nn.Module, cfg: PolicyConfig, instruction: str, temperature: float = 1.0):
        self.policy, self.cfg, self.temperature = _core(policy), cfg, temperature
        self.instr = self.policy.tokenizer.batch([instruction])
        with torch.inference_mode():
            self.prefix = self.policy.encoder.prefix(self.instr)  # the instruction never changes
        self.queue: list[torch.Tensor] = []
        self.generator = torch.Generator()

    def reset(self, seed: int) -> None:
        self.queue.clear()
        self.generator.manual_seed(seed)

    def act(self, state: torch.Tensor) -> torch.Tensor:
        """state (N, 32) -> action (N, 4)."""
        if not self.queue:
            instr = self.instr.expand(state.shape[0], -1)
            chunk = self.policy.sample(state.float(), instr, self.generator, self.temperature, self.prefix)
            self.queue = list(chunk[:, : self.cfg.execute].unbind(1))
        return self.queue.pop(0)


def _core(policy: nn.Module) -> SentinelPolicy:
    """The SentinelPolicy inside a PEFT wrapper (or the policy itself)."""
    core = policy
    while not isinstance(core, SentinelPolicy):
        core = core.get_base_model() if hasattr(core, "get_base_model") else core.model
    return core


def fake_batch(cfg: PolicyConfig, tokenizer: Tokenizer, b: int = 4) -> dict[str, torch.Tensor]:
    """Random inputs of the right shapes, for model tests that need no simulator."""
    return {
        "state": torch.randn(b, STATE_DIM),
        "instr": tokenizer.batch(["pick up the cube"] * b),
        "actions": torch.rand(b, cfg.chunk, ACTION_DIM) * 2 - 1,
        "action_mask": torch.ones(b, cfg.chunk),
    }
