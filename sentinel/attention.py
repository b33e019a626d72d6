"""Attention over a shared prefix without copying it per row.

Every row of a batch attends to the keys/values of its prefix (instruction + thought memory)
and to its own segment (state tokens, then thought tokens). Many rows share a prefix, so the
prefix is encoded once per distinct row (`U` of them) and rows point at theirs with `inverse`.
Instead of gathering a (B, H, P, dh) copy of the prefix for each row, `grouped_attention` lays
the rows out by prefix, (U, H, R * n, dh) with R the largest group, and masks the own-segment
part block-diagonally: the same result as per-row attention, at the cost of the prefix once.
When rows are few and their own segments long (thought tokens), the per-row layout is cheaper
and is used instead. When gradients flow through a segment that attends to all of its own tokens
(the state tokens in training), the split layout is used: the prefix scores are computed per group,
the own-token scores per row, and one softmax runs over both, so neither the prefix's keys nor the
own segment are copied per row, and the backward pass does not scatter per-row copies back into the
prefix (docs/benchmarks.md, adapter training). The layouts give the same
values to float rounding (tests/test_policy.py checks them against each other).
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F


@dataclass(frozen=True)
class Prefix:
    """Per-layer prefix keys/values (U, H, P, dh) and padding (U, P; True = ignore)."""

    k: torch.Tensor
    v: torch.Tensor
    pad: torch.Tensor


@dataclass(frozen=True)
class Context:
    """What a layer's later tokens may attend to: the row's prefix and its own earlier tokens."""

    prefix: Prefix
    inverse: torch.Tensor  # (B,) row -> prefix index
    k: torch.Tensor  # (B, H, m, dh) own earlier tokens (state tokens, generated thought tokens)
    v: torch.Tensor

    def rows(self, idx: torch.Tensor) -> Context:
        return Context(self.prefix, self.inverse[idx], self.k[idx], self.v[idx])

    def extend(self, k: torch.Tensor, v: torch.Tensor) -> Context:
        return Context(self.prefix, self.inverse, torch.cat([self.k, k], 2), torch.cat([self.v, v], 2))


class _Layout:
    """Row <-> (group, slot) placement of a batch by prefix index."""

    def __init__(self, inverse: torch.Tensor, n_groups: int):
        counts = torch.bincount(inverse, minlength=n_groups)
        order = torch.argsort(inverse, stable=True)
        starts = torch.cumsum(counts, 0) - counts
        slot = torch.empty_like(inverse)
        slot[order] = torch.arange(len(inverse)) - starts[inverse[order]]
        self.inverse, self.slot, self.U, self.R = inverse, slot, n_groups, int(counts.max())

    def to_groups(self, x: torch.Tensor) -> torch.Tensor:
        """(B, H, n, dh) -> (U, H, R * n, dh), empty slots zero."""
        b, h, n, dh = x.shape
        g = x.new_zeros(self.U, self.R, h, n, dh)
        g = g.index_put((self.inverse, self.slot), x)
        return g.permute(0, 2, 1, 3, 4).reshape(self.U, h, self.R * n, dh)

    def to_rows(self, g: torch.Tensor, n: int) -> torch.Tensor:
        """(U, H, R * n, dh) -> (B, H, n, dh)."""
        u, h, _, dh = g.shape
        return g.view(u, h, self.R, n, dh).permute(0, 2, 1, 3, 4)[self.inverse, self.slot]


def grouped_attention(q: torch.Tensor, own_k: torch.Tensor, own_v: torch.Tensor, own_mask: torch.Tensor | None,
                      prefix: Prefix, inverse: torch.Tensor) -> torch.Tensor:
    """Row queries q (B, H, nq, dh) over [their prefix ; their own keys own_k (B, H, nk, dh)].

    `own_mask` (nq, nk) bool (True = may attend) applies to every row's own keys (None: all).
    Returns (B, H, nq, dh)."""
    nq, nk = q.shape[2], own_k.shape[2]
    P, B, U = prefix.k.shape[2], q.shape[0], prefix.k.shape[0]
    if own_mask is None and U > 1 and q.requires_grad:
        # training's state tokens; inference keeps the layouts below, so rollouts are unchanged
        return _split_attention(q, own_k, own_v, prefix, _Layout(inverse, U))
    own = own_mask if own_mask is not None else torch.ones(nq, nk, dtype=torch.bool)
    per_row, lay = U == 1, None
    if not per_row:
        lay = _Layout(inverse, U)
        # cost in attention pairs; gathering + scattering back a prefix position costs about 16 of them (measured)
        per_row = B * (nq * (P + nk) + 16 * P) < lay.U * lay.R * nq * (P + lay.R * nk)
    if per_row:
        # one prefix (inference: broadcast, no copy), or few rows with long own segments (thoughts):
        # the plain per-row layout
        take = (lambda x: x.expand(B, *x.shape[1:])) if U == 1 else (lambda x: x[inverse])  # noqa: E731
        keys, vals = torch.cat([take(prefix.k), own_k], 2), torch.cat([take(prefix.v), own_v], 2)
        allowed = torch.cat([(~take(prefix.pad))[:, None, :].expand(-1, nq, -1), own.expand(B, -1, -1)], 2)
        return F.scaled_dot_product_attention(q, keys, vals, attn_mask=allowed[:, None])
    keys = torch.cat([prefix.k, lay.to_groups(own_k)], 2)
    vals = torch.cat([prefix.v, lay.to_groups(own_v)], 2)
    eye = torch.eye(lay.R, dtype=torch.bool)
    block = (eye[:, None, :, None] & own[None, :, None, :]).reshape(lay.R * nq, lay.R * nk)
    allowed = torch.cat([(~prefix.pad)[:, None, :].expand(-1, lay.R * nq, -1),
                         block.expand(lay.U, -1, -1)], 2)[:, None]
    out = F.scaled_dot_product_attention(lay.to_groups(q), keys, vals, attn_mask=allowed)
    return lay.to_rows(out, nq)


def _split_attention(q: torch.Tensor, own_k: torch.Tensor, own_v: torch.Tensor, prefix: Prefix,
                     lay: _Layout) -> torch.Tensor:
    """`grouped_attention` with every own key allowed: scores over the prefix in the grouped layout,
    over the own keys per row, one softmax over both."""
    nq, P, scale = q.shape[2], prefix.k.shape[2], q.shape[-1] ** -0.5
    over_prefix = torch.matmul(lay.to_groups(q), prefix.k.transpose(-1, -2))  # (U, H, R * nq, P)
    over_prefix = over_prefix.masked_fill(prefix.pad[:, None, None, :], float("-inf"))
    over_own = torch.matmul(q, own_k.transpose(-1, -2))  # (B, H, nq, nk)
    weights = (torch.cat([lay.to_rows(over_prefix, nq), over_own], -1) * scale).softmax(-1)
    from_prefix = torch.matmul(lay.to_groups(weights[..., :P]), prefix.v)  # (U, H, R * nq, dh)
    return lay.to_rows(from_prefix, nq) + torch.matmul(weights[..., P:], own_v)
