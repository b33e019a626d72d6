r"""Compact Sentinel policy (paper section 3.1): encoder expert E_vlm, status monitor E_sm and a
flow-matching action expert E_act, sharing E_vlm's keys/values.

    instruction words  +  thought memory M_{t-1} words        state vector (32)
    [token emb + pos]  (the prefix: cached k/v per memory)    [linear per group + pos]
            \__________________________  ____________________________/
                                       \/
        E_vlm: pre-norm transformer blocks (qkv, proj, fc1, fc2), block-causal:
        prefix tokens attend among themselves; state tokens attend to prefix + states;
        thought tokens (when reasoning) attend to prefix + states + earlier thought tokens
              |  per-layer K_t, V_t                         |  lm_head
              v                                             v
    E_sm: [MONITOR] query -> own Q (mq) -> cross-attention   thoughts, generated token by token
          to K_t, V_t per layer -> MLP head -> S_t           (plan / next subtask / recovery)
              |                                             |
              +---- S_t in {Initial, Normal, New-subtask, Error} ----> M_t = apply_thought(M_{t-1})
                                       |
        E_vlm again over (instruction, M_t, state) if M_t changed -> mean of state tokens
                                       |  + status embedding
    x_t (noisy action chunk), t -> E_act: residual MLP (inp, lin, head) -> velocity, Euler t: 0 -> 1

Training (`forward`): L_DCoT = L_flow + lambda (L_thought + L_monitor), with teacher forcing:
the monitor and the thought read M_{t-1}; the action expert reads M_t and the labelled S_t;
L_flow is masked on erroneous actions (action_mask 0). With `monitor='token'` there is no
E_sm: the encoder generates the status as its first thought token (the paper's w/o SM).
Inference is `sentinel.controller.SentinelController` (Algorithm 1). All linear layers are plain
`nn.Linear` so PEFT's LoRA wraps them by name.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from typing import Literal

import torch
import torch.nn.functional as F
from torch import nn

from envs.thoughts import NORMAL, STATUSES
from sentinel.attention import Context, Prefix, grouped_attention
from sentinel.config import PolicyConfig
from sentinel.tokenizer import EOS, PAD, STATUS_TOKEN0, THINK, Tokenizer

STATE_DIM = 32
ACTION_DIM = 4
N_STATUS = len(STATUSES)



class Block(nn.Module):
    """Pre-norm transformer block with explicit linear layers (LoRA-friendly).

    `forward(x, pad)`: self-attention of a prefix segment (key padding `pad`).
    `forward(x, prefix=, inverse=, earlier=, causal=)`: a later segment: rows attend to their
    prefix, to their own `earlier` tokens' k/v and to themselves (causally if `causal`).
    Returns the new x and x's own (k, v).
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

    def forward(self, x: torch.Tensor, pad: torch.Tensor | None = None, prefix: Prefix | None = None,
                inverse: torch.Tensor | None = None, earlier: tuple[torch.Tensor, torch.Tensor] | None = None,
                causal: bool = False):
        b, n, d = x.shape
        q, k, v = (t.transpose(1, 2) for t in self.qkv(self.ln1(x)).view(b, n, 3, self.n_heads, d // self.n_heads)
                   .unbind(2))
        if prefix is None:
            att = F.scaled_dot_product_attention(q, k, v, attn_mask=~pad[:, None, None, :])
        else:
            own_k, own_v, m = k, v, 0
            if earlier is not None:
                own_k, own_v, m = torch.cat([earlier[0], k], 2), torch.cat([earlier[1], v], 2), earlier[0].shape[2]
            mask = None
            if causal and n > 1:  # one new token may attend to everything before it
                mask = torch.cat([torch.ones(n, m, dtype=torch.bool), torch.ones(n, n, dtype=torch.bool).tril()], 1)
            att = grouped_attention(q, own_k, own_v, mask, prefix, inverse)
        x = x + self.proj(att.transpose(1, 2).reshape(b, n, d))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x)))), (k, v)


    def decode(self, x: torch.Tensor, keys: torch.Tensor, vals: torch.Tensor, bias: torch.Tensor, n: int):
        """One new token per row (B, 1, d) with a preallocated cache: writes its k/v at slot n,
        attends to slots 0..n (`bias` (B * heads, 1, S): 0 where a slot may be attended, -inf
        where not). Same function as `forward` with `earlier`, with as few ops as a step allows."""
        b, _, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, 3, self.n_heads, d // self.n_heads).unbind(1)
        keys[:, :, n], vals[:, :, n] = k, v
        scores = torch.baddbmm(bias[:, :, : n + 1], q.reshape(b * self.n_heads, 1, -1),
                               keys[:, :, : n + 1].flatten(0, 1).transpose(1, 2), alpha=q.shape[-1] ** -0.5)
        att = torch.bmm(scores.softmax(-1), vals[:, :, : n + 1].flatten(0, 1))
        x = x + self.proj(att.view(b, 1, d))
        return x + self.fc2(F.gelu(self.fc1(self.ln2(x))))


class Encoder(nn.Module):
    """E_vlm: one transformer over three segments, each with its own per-layer k/v:

    * `prefix(tokens)`: instruction + thought-memory tokens, bidirectional, one row per distinct
      prefix (cached at inference; it changes only when the memory does);
    * `states(state, prefix, inverse)`: state tokens over their prefix + states -> features and
      a per-layer `Context` (prefix + state k/v) for the monitor and the thoughts;
    * `thoughts(tokens, context)`: thought tokens, causal, over the context (teacher forcing in
      training; one token at a time with a growing context when generating).
    """

    def __init__(self, cfg: PolicyConfig, vocab_size: int, prefix_len: int):
        super().__init__()
        d, self.k = cfg.d_model, cfg.state_tokens
        self.group = math.ceil(STATE_DIM / self.k)
        self.tok = nn.Embedding(vocab_size, d, padding_idx=PAD)
        self.state_in = nn.Linear(self.group, d)
        self.pos = nn.Parameter(torch.zeros(prefix_len, d))
        self.state_pos = nn.Parameter(torch.zeros(self.k, d))
        self.thought_pos = nn.Parameter(torch.zeros(cfg.thought_len + 2, d))
        self.blocks = nn.ModuleList(Block(d, cfg.n_heads, cfg.ff_mult) for _ in range(cfg.n_layers))
        self.ln = nn.LayerNorm(d)
        for p in (self.pos, self.state_pos, self.thought_pos):
            nn.init.normal_(p, std=0.02)

    def prefix(self, tokens: torch.Tensor) -> list[Prefix]:
        x, pad = self.tok(tokens) + self.pos[: tokens.shape[1]], tokens == PAD
        out = []
        for blk in self.blocks:
            x, (k, v) = blk(x, pad)
            out.append(Prefix(k, v, pad))
        return out

    def states(self, state: torch.Tensor, prefix: list[Prefix], inverse: torch.Tensor):
        """(B, 32) normalised states -> features (B, state_tokens, d) and per-layer Context."""
        b = state.shape[0]
        s = self.state_in(F.pad(state, (0, self.group * self.k - STATE_DIM)).view(b, self.k, self.group))
        s = s + self.state_pos
        out = []
        for blk, pre in zip(self.blocks, prefix):
            s, (k, v) = blk(s, prefix=pre, inverse=inverse)
            out.append(Context(pre, inverse, k, v))
        return self.ln(s), out

    def thoughts(self, tokens: torch.Tensor, context: list[Context], start: int = 0):
        """Thought tokens at positions start.. -> final hidden states, and their per-layer (k, v)."""
        x = self.tok(tokens) + self.thought_pos[start: start + tokens.shape[1]]
        out = []
        for blk, ctx in zip(self.blocks, context):
            x, kv = blk(x, prefix=ctx.prefix, inverse=ctx.inverse, earlier=(ctx.k, ctx.v), causal=True)
            out.append(kv)
        return self.ln(x), out


class StatusMonitor(nn.Module):
    """E_sm: a learnable [MONITOR] query, projected by each layer's own Q matrix (`mq`), cross-
    attends to E_vlm's keys/values of the same layer; an MLP head gives the status logits."""

    def __init__(self, cfg: PolicyConfig):
        super().__init__()
        d, self.n_heads = cfg.d_model, cfg.n_heads
        self.query = nn.Parameter(torch.randn(d) * 0.02)
        self.layers = nn.ModuleList(nn.ModuleDict({
            "ln1": nn.LayerNorm(d), "mq": nn.Linear(d, d), "mproj": nn.Linear(d, d),
            "ln2": nn.LayerNorm(d), "mfc1": nn.Linear(d, cfg.ff_mult * d), "mfc2": nn.Linear(cfg.ff_mult * d, d),
        }) for _ in range(cfg.n_layers))
        self.ln = nn.LayerNorm(d)
        self.mhead1 = nn.Linear(d, d)
        self.mhead2 = nn.Linear(d, N_STATUS)

    def forward(self, context: list[Context]) -> torch.Tensor:
        """Per-layer Context (prefix + state k/v) -> status logits (B, 4)."""
        b, d = context[0].k.shape[0], self.query.shape[0]
        h = self.query.expand(b, 1, d)
        for layer, ctx in zip(self.layers, context):
            q = layer["mq"](layer["ln1"](h)).view(b, 1, self.n_heads, d // self.n_heads).transpose(1, 2)
            att = grouped_attention(q, ctx.k, ctx.v, None, ctx.prefix, ctx.inverse)
            h = h + layer["mproj"](att.transpose(1, 2).reshape(b, 1, d))
            h = h + layer["mfc2"](F.gelu(layer["mfc1"](layer["ln2"](h))))
        return self.mhead2(F.gelu(self.mhead1(self.ln(h[:, 0]))))


class ResidualLinear(nn.Module):
    def __init__(self, d: int):
        super().__init__()
        self.norm = nn.LayerNorm(d)
        self.lin = nn.Linear(d, d)

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return h + F.silu(self.lin(self.norm(h)))


Solver = Literal["euler", "midpoint", "heun"]
SOLVER_EVALUATIONS = {"euler": 1, "midpoint": 2, "heun": 2}
"""Velocity-field evaluations per integration step of each solver."""


def time_embedding(t: torch.Tensor, dim: int = 32) -> torch.Tensor:
    half = dim // 2
    freqs = torch.exp(-math.log(1000.0) * torch.arange(half, dtype=t.dtype) / half)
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

    def integrate(self, ctx: torch.Tensor, x: torch.Tensor, steps: int, solver: Solver = "euler") -> torch.Tensor:
        """Integrate the velocity field t: 0 -> 1 in `steps` steps of `solver` (`SOLVER_EVALUATIONS`
        evaluations each): `euler` (the training schedule's), `midpoint` or `heun` (second order).
        With a plain (merged) input layer, the context and time parts of its matmul are computed once
        instead of at every evaluation (same function)."""
        if solver not in SOLVER_EVALUATIONS:
            raise ValueError(f"solver must be one of {', '.join(SOLVER_EVALUATIONS)}, got {solver!r}")
        dt = 1.0 / steps
        ts = torch.arange(steps, dtype=ctx.dtype) * dt
        # every time an evaluation may ask for: each step's start (Euler's only), middle and end
        times = ts if solver == "euler" else torch.cat([ts, ts + dt / 2, ts + dt])
        if type(self.inp) is not nn.Linear:  # LoRA-wrapped during training: the generic path

            def v(x_: torch.Tensor, j: int) -> torch.Tensor:
                return self(ctx, x_, times[j].expand(x_.shape[0]))
        else:
            d = ctx.shape[1]
            w, b = self.inp.weight, self.inp.bias
            w_ctx, w_x, w_t = w[:, :d], w[:, d:d + self.flat], w[:, d + self.flat:]
            base = F.linear(ctx, w_ctx, b)
            t_parts = F.linear(time_embedding(times), w_t)

            def v(x_: torch.Tensor, j: int) -> torch.Tensor:
                return self._rest(base + F.linear(x_.flatten(1), w_x) + t_parts[j], x_)

        for i in range(steps):
            start, middle, end = i, steps + i, 2 * steps + i
            if solver == "euler":
                x = x + dt * v(x, start)
            elif solver == "midpoint":
                x = x + dt * v(x + (dt / 2) * v(x, start), middle)
            else:  # heun
                v0 = v(x, start)
                x = x + (dt / 2) * (v0 + v(x + dt * v0, end))
        return x


class SentinelPolicy(nn.Module):
    """forward(batch) -> (L_DCoT, loss_dict). The inference pieces (`encode`, `status_logits`,
    `generate_thought`, `act_context`, `sample_actions`) are what the controller composes."""

    def __init__(self, cfg: PolicyConfig, tokenizer: Tokenizer):
        super().__init__()
        self.cfg, self.tokenizer = cfg, tokenizer
        self.encoder = Encoder(cfg, len(tokenizer.vocab), tokenizer.max_len + cfg.memory_len)
        self.monitor = StatusMonitor(cfg) if cfg.monitor == "expert" else None
        self.lm_head = nn.Linear(cfg.d_model, len(tokenizer.vocab))
        self.status_emb = nn.Embedding(N_STATUS, cfg.d_model)
        self.expert = ActionExpert(cfg)
        self.register_buffer("state_mean", torch.zeros(STATE_DIM))
        self.register_buffer("state_std", torch.ones(STATE_DIM))

    def set_normalisation(self, states: torch.Tensor) -> None:
        self.state_mean.copy_(states.mean(0))
        self.state_std.copy_(states.std(0).clamp_min(1e-3))

    # -- building blocks ----------------------------------------------------------------------
    def prefix_tokens(self, instr: torch.Tensor, memory: torch.Tensor) -> torch.Tensor:
        """Instruction + memory tokens, trailing all-<pad> columns dropped (exact: padding is
        never attended to)."""
        prefix = torch.cat([instr, memory], 1)
        used = int((prefix != PAD).any(0).nonzero().max()) + 1 if bool((prefix != PAD).any()) else 1
        return prefix[:, :used]

    def encode(self, state: torch.Tensor, prefix: torch.Tensor) -> tuple[torch.Tensor, list[Context]]:
        """States (B, 32) with prefix tokens (B, P) -> state features and the per-layer Context
        (prefix + state k/v). Each distinct prefix row is encoded once."""
        uniq, inverse = torch.unique(prefix, dim=0, return_inverse=True)
        return self.encode_with(state, self.encoder.prefix(uniq), inverse)

    def encode_with(self, state: torch.Tensor, prefix: list[Prefix], inverse: torch.Tensor):
        return self.encoder.states((state - self.state_mean) / self.state_std, prefix, inverse)

    def status_logits(self, context: list[Context]) -> torch.Tensor:
        """S_t logits (B, 4): from E_sm, or (w/o SM) from the encoder's first thought token."""
        if self.monitor is not None:
            return self.monitor(context)
        start = torch.full((context[0].k.shape[0], 1), THINK, dtype=torch.long)
        h, _ = self.encoder.thoughts(start, context)
        return self.lm_head(h[:, 0])[:, STATUS_TOKEN0:STATUS_TOKEN0 + N_STATUS]

    def act_context(self, feats: torch.Tensor, status: torch.Tensor) -> torch.Tensor:
        return feats.mean(1) + self.status_emb(status)

    def sample_actions(self, ctx: torch.Tensor, generator: torch.Generator | None = None,
                       temperature: float = 1.0) -> torch.Tensor:
        x = temperature * torch.randn((ctx.shape[0], self.cfg.chunk, ACTION_DIM), generator=generator)
        return self.integrate(ctx, x.to(ctx.dtype))

    def integrate(self, ctx: torch.Tensor, x: torch.Tensor, steps: int | None = None,
                  solver: Solver = "euler") -> torch.Tensor:
        """Action chunk (B, chunk, 4) in [-1, 1] from initial noise x (B, chunk, 4), in `steps` steps
        (None: `policy.flow_steps`) of `solver`."""
        return self.expert.integrate(ctx, x, steps or self.cfg.flow_steps, solver).clamp(-1.0, 1.0)

    def thought_start(self, status: torch.Tensor) -> torch.Tensor:
        """First input tokens of a thought: the status token (after <think> in token mode)."""
        tok = (STATUS_TOKEN0 + status)[:, None]
        if self.monitor is None:
            tok = torch.cat([torch.full_like(tok, THINK), tok], 1)
        return tok

    @torch.inference_mode()
    def generate_thought(self, context: list[Context], status: torch.Tensor,
                         drafts: list[list[int] | None] | None = None,
                         decoder: Decoder | None = None) -> list[list[int]]:
        """Greedy autoregressive thought per row, conditioned on its status; token ids without <eos>.

        `drafts` (one per row, or None): a guess of the row's thought, typically the one it generated
        for the same status last time. All drafts are checked in one teacher-forced pass: the
        greedy token at every position given the draft before it. A row keeps the draft's tokens up
        to the first position where greedy decoding disagrees, plus the greedy token there, so the
        result is the same as without drafts (greedy decoding is deterministic); a row whose whole
        draft and <eos> are confirmed needs no decoding step at all. The other rows decode on from
        the shortest confirmed prefix among them. `decoder`: the token-by-token loop (`Decoder`;
        default `decode_eager`)."""
        b, max_new = status.shape[0], self.cfg.thought_len
        out: list[list[int] | None] = [None] * b
        known: list[list[int]] = [[] for _ in range(b)]
        confirmed, checked = self._confirm_drafts(context, status, drafts or [None] * b)
        for i, conf in confirmed.items():
            if EOS in conf:
                out[i] = conf[: conf.index(EOS)]
            elif len(conf) >= max_new:
                out[i] = conf
            else:
                known[i] = conf
        rest = [i for i in range(b) if out[i] is None]
        if rest:
            sub = torch.tensor(rest)
            n_known = min(len(known[i]) for i in rest)
            ctx = context if len(rest) == b else [c.rows(sub) for c in context]
            pre = None
            if n_known:  # every row left has a draft: the check pass already holds what decoding needs
                n_known -= 1  # the last known token was predicted there, not fed
                idx, h, own = checked
                j = torch.tensor([idx.index(i) for i in rest])
                s = self.thought_start(status[:1]).shape[1]
                pre = (h[j, s - 1 + n_known: s + n_known], [(k[j, :, : s + n_known], v[j, :, : s + n_known])
                                                            for k, v in own])
            forced = torch.tensor([known[i][:n_known] for i in rest], dtype=torch.long).view(len(rest), n_known)
            for i, ids in zip(rest, self._greedy(ctx, status[sub], forced, pre, decoder)):
                out[i] = ids
        return out

    def _confirm_drafts(self, context: list[Context], status: torch.Tensor, drafts: list[list[int] | None]):
        """Row -> the greedy tokens one teacher-forced pass over its draft confirms (the draft's
        agreeing prefix, then the greedy token where it first disagrees or ends); and the pass
        itself (checked rows, hidden states, per-layer k/v) for decoding on from there."""
        max_new = self.cfg.thought_len
        drafts = [d[:max_new] if d else None for d in drafts]
        idx = [i for i, d in enumerate(drafts) if d]
        if not idx:
            return {}, None
        rows = torch.tensor(idx)
        body = torch.full((len(idx), max(len(drafts[i]) for i in idx)), EOS, dtype=torch.long)
        for j, i in enumerate(idx):
            body[j, : len(drafts[i])] = torch.tensor(drafts[i], dtype=torch.long)
        start = self.thought_start(status[rows])  # causal: what follows a short draft changes nothing before it
        h, own = self.encoder.thoughts(torch.cat([start, body], 1), [c.rows(rows) for c in context])
        greedy = self.lm_head(h[:, start.shape[1] - 1:]).argmax(-1).tolist()  # [j][n]: token n given draft[:n]
        confirmed = {}
        for j, i in enumerate(idx):
            d, g = drafts[i], greedy[j]
            n = next((n for n in range(len(d)) if g[n] != d[n]), len(d))
            confirmed[i] = (d[:n] + [g[n]])[:max_new]  # a thought stops at max_new tokens
        return confirmed, (idx, h, own)

    def _greedy(self, context: list[Context], status: torch.Tensor, forced: torch.Tensor,
                pre: tuple[torch.Tensor, list] | None = None, decoder: Decoder | None = None) -> list[list[int]]:
        """Greedy decoding after the start tokens and `forced` (B, n) known first tokens.

        Start and known tokens go through the encoder at once (or come as `pre`: the hidden state
        at the last of them and their per-layer k/v); then one token per step by `decoder`
        (default `decode_eager`), from each layer's keys/values so far (prefix, states, thought)."""
        start = self.thought_start(status)
        h, own = pre or self.encoder.thoughts(torch.cat([start, forced], 1), context)
        kv = [(torch.cat([c.prefix.k[c.inverse], c.k, k], 2), torch.cat([c.prefix.v[c.inverse], c.v, v], 2))
              for c, (k, v) in zip(context, own)]
        prefix_pad = context[0].prefix.pad[context[0].inverse]
        toks, steps = (decoder or decode_eager)(self, h[:, -1], kv, prefix_pad, start.shape[1], forced)
        out = []
        for row in toks[:, :steps].tolist():  # a row's thought: its tokens before the first <eos>
            out.append(row[: row.index(EOS)] if EOS in row else row)
        return out

    # -- training -------------------------------------------------------------------------------
    def forward(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float]]:
        """batch: state (B,32), instr (B,L), mem_in / mem_out (B,Lm) memory tokens before / after
        the step's thought, status (B,), thought (B,Lt) thought ids ending in <eos> (all <pad>: none),
        supervised (B,) 1 where status/thought are labels (EC-Gen) and 0 where they are the
        policy's own (SECL rollouts), actions (B,chunk,4), action_mask (B,chunk)."""
        loss, metrics, _ = self.losses(batch)
        return loss, metrics

    def losses(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, dict[str, float], torch.Tensor]:
        """`forward`'s loss and metrics, and the rows' action context (what the action expert read)."""
        l_flow, aux, metrics, ctx = self.loss_terms(batch)
        return l_flow + self.cfg.reason_weight * aux, metrics, ctx

    def loss_terms(self, batch: dict[str, torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor, dict[str, float],
                                                                  torch.Tensor]:
        """(L_flow, L_monitor + L_thought, metrics, the rows' action context): `losses` before weighting."""
        state, instr, status = batch["state"], batch["instr"], batch["status"]
        feats, context = self.encode(state, self.prefix_tokens(instr, batch["mem_in"]))
        sup = batch["supervised"] > 0
        metrics: dict[str, float] = {}
        aux = torch.zeros(())
        if sup.any():
            l_mon, l_th = self._reason_losses(context, status, batch["thought"], sup)
            aux = l_mon + l_th
            metrics |= {"monitor_loss": float(l_mon.detach()), "thought_loss": float(l_th.detach())}
        changed = (batch["mem_out"] != batch["mem_in"]).any(1)
        if changed.any():
            idx = changed.nonzero().flatten()
            f2, _ = self.encode(state[idx], self.prefix_tokens(instr[idx], batch["mem_out"][idx]))
            feats = feats.index_copy(0, idx, f2)
        ctx = self.act_context(feats, status)
        l_flow = self.flow_loss(ctx, batch["actions"], batch["action_mask"])
        return l_flow, aux, metrics | {"flow_loss": float(l_flow.detach())}, ctx

    def flow_loss(self, ctx, actions, mask) -> torch.Tensor:
        """L_flow of action chunks given their action contexts (rows' masked mean)."""
        noise = torch.randn_like(actions)
        t = torch.rand(actions.shape[0])
        x_t = (1 - t)[:, None, None] * noise + t[:, None, None] * actions
        err = (self.expert(ctx, x_t, t) - (actions - noise)).pow(2).mean(-1)
        return (err * mask).sum() / mask.sum().clamp_min(1.0)

    def _reason_losses(self, context, status, thought, sup) -> tuple[torch.Tensor, torch.Tensor]:
        """L_monitor (CE of the status: over the 4 statuses from E_sm, or over the vocabulary for
        the encoder's status token) and L_thought (CE over thought tokens), teacher-forced."""
        rows = sup.nonzero().flatten()
        ctx = [c.rows(rows) for c in context]
        st, th = status[rows], thought[rows]
        if self.monitor is not None:
            l_mon = F.cross_entropy(self.monitor(ctx), st)
        else:
            start = torch.full((len(rows), 1), THINK, dtype=torch.long)
            l_mon = F.cross_entropy(self.lm_head(self.encoder.thoughts(start, ctx)[0][:, 0]), STATUS_TOKEN0 + st)
        think = (st != NORMAL).nonzero().flatten()  # Normal: no thought
        if not len(think):
            return l_mon, torch.zeros(())
        think = think[torch.randperm(len(think))[: self.cfg.thought_rows]]
        ctx, st, th = [c.rows(think) for c in ctx], st[think], th[think]
        th = th[:, : max(int((th != PAD).sum(1).max()), 1)]  # trailing padding dropped
        start = self.thought_start(st)
        h, _ = self.encoder.thoughts(torch.cat([start, th[:, :-1]], 1), ctx)
        logits = self.lm_head(h[:, start.shape[1] - 1:])  # the positions that predict the thought
        return l_mon, F.cross_entropy(logits.flatten(0, 1), th.flatten(), ignore_index=PAD)

    # -- stateless sampling (no reasoning; pyfunc and tests) -----------------------------------
    @torch.inference_mode()
    def sample(self, state: torch.Tensor, instr: torch.Tensor, generator: torch.Generator | None = None,
               temperature: float = 1.0, memory: torch.Tensor | None = None,
               status: torch.Tensor | None = None) -> torch.Tensor:
        """Action chunk (B, chunk, 4) in [-1, 1] for a given memory (default empty) and status
        (default Normal), without monitoring or thinking."""
        b = state.shape[0]
        memory = memory if memory is not None else torch.full((b, self.cfg.memory_len), PAD, dtype=torch.long)
        status = status if status is not None else torch.full((b,), NORMAL, dtype=torch.long)
        feats, _ = self.encode(state, self.prefix_tokens(instr, memory))
        return self.sample_actions(self.act_context(feats, status), generator, temperature)


Decoder = Callable[..., tuple[torch.Tensor, int]]
"""decoder(policy, h (B, d) hidden state at the last fed token, kv per layer (B, H, n0, dh) keys /
values so far, prefix_pad (B, P) True at the prefix's padding, pos (position of the first token
after the start tokens), forced (B, n_known)) -> (tokens (B, thought_len) with <eos> after a row's
end, steps decoded). `decode_eager`, or `sentinel.engine.CompiledKernels.decode` (fixed shapes)."""


def decode_eager(policy: SentinelPolicy, h: torch.Tensor, kv: list[tuple[torch.Tensor, torch.Tensor]],
                 prefix_pad: torch.Tensor, pos: int, forced: torch.Tensor) -> tuple[torch.Tensor, int]:
    """The token-by-token loop of greedy decoding in eager PyTorch: each layer's keys/values in a
    preallocated cache, a row that has produced <eos> leaves the batch."""
    enc, (b, n_known), max_new = policy.encoder, forced.shape, policy.cfg.thought_len
    n0 = kv[0][0].shape[2]
    caches = []
    for k, v in kv:
        keys = k.new_empty(b, k.shape[1], n0 + max_new, k.shape[3])
        vals = torch.empty_like(keys)
        keys[:, :, :n0], vals[:, :, :n0] = k, v
        caches.append((keys, vals))
    # padding of the prefix: -inf; every state / thought slot may be attended (causality is
    # the slot order: a step only sees slots 0..n)
    pad = torch.cat([prefix_pad, torch.zeros(b, n0 - prefix_pad.shape[1] + max_new, dtype=torch.bool)], 1)
    heads = caches[0][0].shape[1]
    bias = torch.zeros(pad.shape, dtype=h.dtype).masked_fill_(pad, float("-inf"))
    bias = bias.repeat_interleave(heads, 0)[:, None]  # (B * heads, 1, S), the layout of decode's bmm
    toks = torch.full((b, max_new), EOS, dtype=torch.long)
    toks[:, :n_known] = forced
    live = torch.arange(b)  # rows still decoding; a row leaves the batch at its <eos>
    steps = n_known
    for i in range(n_known, max_new):
        nxt = policy.lm_head(h).argmax(-1)
        toks[live, i] = nxt
        steps = i + 1
        going = nxt != EOS
        if not bool(going.any()) or pos + i >= enc.thought_pos.shape[0]:
            break
        if not bool(going.all()):
            keep = going.nonzero().flatten()
            live, nxt = live[keep], nxt[keep]
            caches = [(keys[keep], vals[keep]) for keys, vals in caches]
            bias = bias.view(-1, heads, *bias.shape[1:])[keep].flatten(0, 1)
        x = enc.tok(nxt[:, None]) + enc.thought_pos[pos + i]
        for blk, (keys, vals) in zip(enc.blocks, caches):
            x = blk.decode(x, keys, vals, bias, n0 + i - n_known)
        h = enc.ln(x)[:, -1]
    return toks, steps


def core_policy(policy: nn.Module) -> SentinelPolicy:
    """The SentinelPolicy inside a PEFT wrapper (or the policy itself)."""
    core = policy
    while not isinstance(core, SentinelPolicy):
        core = core.get_base_model() if hasattr(core, "get_base_model") else core.model
    return core


def fake_batch(cfg: PolicyConfig, tokenizer: Tokenizer, b: int = 4) -> dict[str, torch.Tensor]:
    """Random inputs of the right shapes (statuses cycle through all four), for model tests
    that need no simulator."""
    status = torch.arange(b) % N_STATUS
    thought = torch.full((b, cfg.thought_len), PAD, dtype=torch.long)
    mem_in = tokenizer.fixed("now : grasp", cfg.memory_len).expand(b, -1).clone()
    mem_out = mem_in.clone()
    for i in range(b):
        if int(status[i]) != NORMAL:
            thought[i] = tokenizer.fixed("now : carry cube", cfg.thought_len, eos=True)
            mem_out[i] = tokenizer.fixed("now : carry cube", cfg.memory_len)
    return {
        "state": torch.randn(b, STATE_DIM),
        "instr": tokenizer.batch(["pick up the cube"] * b),
        "mem_in": mem_in, "mem_out": mem_out, "status": status, "thought": thought,
        "supervised": torch.ones(b),
        "actions": torch.rand(b, cfg.chunk, ACTION_DIM) * 2 - 1,
        "action_mask": torch.ones(b, cfg.chunk),
    }
