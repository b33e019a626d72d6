"""OC-Adapter and EMA fusion: the adapter half of Self-Evolving Continual Learning (paper sec. 3.3).

The policy's weights are W_deploy = W_base + dW_offline. Each SECL round trains a fresh online
LoRA adapter dW_online under L_SECL = L_task + beta * L_ortho, then consolidates it by EMA
fusion, dW_offline <- alpha * dW_offline + (1 - alpha) * dW_online.

    x ──> base Linear (frozen) ──────────────────────────┐
     ├──> A_offline ──> B_offline   (frozen)   * s_off ──┼──> sum ──> y
     └──> A_online  ──> B_online    (trained)  * s_on  ──┘
                             └── L_ortho = sum_layers ||B_offline^T B_online||_F^2

Both adapters are PEFT LoRA adapters named "offline" and "online" on one `PeftModel`; both are
active in the forward pass (PEFT's `LoraModel.set_adapter([...])` sums every active adapter).
After every call here, only the online adapter's parameters have requires_grad=True: PEFT marks
every active adapter trainable, so `_arrange` overrides that explicitly.

Scaling conventions (s = lora_alpha / r is PEFT's per-adapter scale):
- `ortho_loss` uses the raw `lora_B` weights, the paper's form; scaling does not enter, since it
  is a constant per adapter that only rescales the penalty (absorb it into beta).
- `fuse` folds s and the EMA weights into A, so the fused adapter has scaling exactly 1
  (lora_alpha == r) and B_offline is the column stack of the past online B's: L_ortho keeps
  penalising overlap with every direction learned before, at its trained magnitude.
"""
from __future__ import annotations

import copy
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path

import torch
from peft import LoraConfig, PeftModel, get_peft_model
from peft.tuners.lora import Linear as LoraLinear
from peft.tuners.lora import LoraLayer
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

OFFLINE = "offline"
ONLINE = "online"
Factors = dict[str, tuple[torch.Tensor, torch.Tensor]]  # layer name -> (B, A)


class LoraSpec(BaseModel):
    """Shape of one LoRA adapter; validation errors name the field and the bad value."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    r: int = Field(8, gt=0, description="LoRA rank of each adapted layer.")
    lora_alpha: float = Field(16.0, gt=0, description="LoRA alpha; PEFT scales B @ A by lora_alpha / r.")
    target_modules: list[str] = Field(
        min_length=1, description="Names or dotted suffixes of the nn.Linear modules to adapt."
    )
    dropout: float = Field(0.0, ge=0.0, lt=1.0, description="Dropout on the adapter's input.")

    def to_lora_config(self) -> LoraConfig:
        return LoraConfig(
            r=self.r, lora_alpha=self.lora_alpha, target_modules=list(self.target_modules),
            lora_dropout=self.dropout, bias="none",
        )


@dataclass
class FuseReport:
    """What one EMA fusion did, with its own check against the formula.

    `max_abs_deviation` compares the adapter as written back into PEFT with the dense formula;
    exact fusion leaves only float32 rounding there, a rank cap adds its truncation.
    """

    alpha: float
    rank_cap: int | None
    rule: str  # "ema" (old offline weighted by alpha) or "residual" (old offline kept whole)
    layer_alpha: dict[str, float]  # layers fused at another alpha than `alpha` (`fuse(alphas=...)`)
    rank_before: dict[str, tuple[int, int]]  # layer -> (offline rank, online rank); 0 = absent
    rank_after: dict[str, int]  # layer -> rank of the new offline factors (before zero padding)
    max_abs_deviation: float  # max |realised dW - (keep dW_off + (1-alpha) dW_on)| over all layers
    truncation_error: dict[str, float]  # ||realised - formula||_F / ||formula||_F; 0 when exact
    overall_truncation_error: float  # the same over all layers stacked; 0 when exact


def attach(model: nn.Module, spec: LoraSpec) -> PeftModel:
    """Wrap `model` (in place, as PEFT does) with a fresh "online" adapter; base weights frozen.

    This starts round 1, which has no offline adapter yet. Later rounds get their online adapter
    from `add_online` after `fuse` or `load_adapter`.
    """
    peft_model = get_peft_model(model, spec.to_lora_config(), adapter_name=ONLINE)
    _lora_layers(peft_model)  # fail early on non-Linear targets
    _arrange(peft_model)
    return peft_model


def add_online(peft_model: PeftModel, spec: LoraSpec) -> None:
    """Add a fresh "online" adapter (B = 0, so outputs are unchanged) next to the offline one."""
    if ONLINE in peft_model.peft_config:
        raise ValueError(f"adapter {ONLINE!r} already exists; fuse or delete it first")
    peft_model.add_adapter(ONLINE, spec.to_lora_config())
    _lora_layers(peft_model)
    _arrange(peft_model)


def ortho_loss(peft_model: PeftModel) -> torch.Tensor:
    """L_ortho = sum over layers of ||B_offline^T B_online||_F^2 on the raw lora_B weights.

    Gradient reaches only B_online (B_offline is detached). A layer without an offline adapter
    contributes a differentiable zero, so `.backward()` works in round 1 too.
    """
    terms = []
    for _, layer in _lora_layers(peft_model):
        if ONLINE not in layer.lora_B:
            continue
        b_on = layer.lora_B[ONLINE].weight
        if OFFLINE in layer.lora_B:
            terms.append((layer.lora_B[OFFLINE].weight.detach().T @ b_on).square().sum())
        else:
            terms.append(b_on.sum() * 0.0)
    return torch.stack(terms).sum() if terms else torch.zeros(())


def dense_deltas(peft_model: PeftModel, adapter_name: str) -> dict[str, torch.Tensor]:
    """Per layer, dW = scaling * B @ A of one adapter, in float64 (out x in)."""
    deltas = {}
    for name, layer in _lora_layers(peft_model):
        if adapter_name in layer.lora_A:
            b, a = layer.lora_B[adapter_name].weight.double(), layer.lora_A[adapter_name].weight.double()
            deltas[name] = layer.scaling[adapter_name] * (b @ a)
    return deltas


def fuse(peft_model: PeftModel, alpha: float, rank_cap: int | None = None, rule: str = "ema",
         alphas: dict[str, float] | None = None) -> FuseReport:
    """EMA fusion dW_offline <- alpha * dW_offline + (1 - alpha) * dW_online, per layer.

    `alphas` gives some layers (by name, as `layer_names` lists them) an alpha of their own.

    `rule="residual"` keeps the whole old adapter instead: dW_offline <- dW_offline + (1 - alpha)
    * dW_online. The online adapter is trained with the offline one active, so it learns a residual
    on top of W_deploy; the EMA then also shrinks what earlier rounds learned by alpha each round
    (with alpha 0.5, round 2 undoes half of round 1), while `residual` only adds the new step.

    Exact by default: the new offline factors are B = [B_off | B_on], A = [alpha s_off A_off ;
    (1 - alpha) s_on A_on], rank r_off + r_on. A missing offline adapter counts as dW_off = 0.
    With `rank_cap`, each fused dW is replaced by its best rank-<=cap approximation (truncated
    SVD, taken from QR factors of B and A^T, so no dense SVD). A layer whose rank is below the
    adapter's r is zero-padded (PEFT keeps one r per adapter). Afterwards the online adapter is
    gone and the new offline adapter is active and frozen.
    """
    if not 0.0 <= alpha <= 1.0:
        raise ValueError(f"alpha must be in [0, 1], got alpha={alpha!r}")
    if rule not in ("ema", "residual"):
        raise ValueError(f"rule must be 'ema' or 'residual', got rule={rule!r}")
    if rank_cap is not None and rank_cap < 1:
        raise ValueError(f"rank_cap must be >= 1 or None, got rank_cap={rank_cap!r}")
    if ONLINE not in peft_model.peft_config:
        raise ValueError(f"no {ONLINE!r} adapter to fuse")
    alphas = dict(alphas or {})
    if unknown := sorted(set(alphas) - set(layer_names(peft_model))):
        raise ValueError(f"alphas: not adapted layers: {unknown}")
    if bad := {k: a for k, a in alphas.items() if not 0.0 <= a <= 1.0}:
        raise ValueError(f"alphas must be in [0, 1], got {bad}")

    def weights(name: str) -> tuple[float, float]:  # (old offline, online) of one layer
        a = alphas.get(name, alpha)
        return (a if rule == "ema" else 1.0), 1.0 - a

    d_off, d_on = dense_deltas(peft_model, OFFLINE), dense_deltas(peft_model, ONLINE)
    factors, rank_before = {}, {}
    for name, layer in _lora_layers(peft_model):
        parts = [(n, w) for n, w in zip((OFFLINE, ONLINE), weights(name), strict=True) if n in layer.lora_A]
        if not parts:
            continue
        rank_before[name] = (layer.r.get(OFFLINE, 0), layer.r.get(ONLINE, 0))
        b = torch.cat([layer.lora_B[n].weight.double() for n, _ in parts], dim=1)
        a = torch.cat([w * layer.scaling[n] * layer.lora_A[n].weight.double() for n, w in parts], dim=0)
        factors[name] = (b, a) if rank_cap is None else _truncate(b, a, rank_cap)
    _install_offline(peft_model, factors)

    realised = dense_deltas(peft_model, OFFLINE)
    deviation, trunc, err2_all, norm2_all = 0.0, {}, 0.0, 0.0
    for name in factors:
        zero = torch.zeros_like(realised[name])
        keep, new = weights(name)
        target = keep * d_off.get(name, zero) + new * d_on.get(name, zero)
        diff = realised[name] - target
        deviation = max(deviation, diff.abs().max().item())
        err2, norm2 = diff.square().sum().item(), target.square().sum().item()
        trunc[name] = _relative(err2, norm2) if rank_cap is not None else 0.0
        err2_all, norm2_all = err2_all + err2, norm2_all + norm2
    return FuseReport(
        alpha=alpha, rank_cap=rank_cap, rule=rule, layer_alpha={k: a for k, a in alphas.items() if a != alpha},
        rank_before=rank_before,
        rank_after={name: b.shape[1] for name, (b, _) in factors.items()},
        max_abs_deviation=deviation, truncation_error=trunc,
        overall_truncation_error=_relative(err2_all, norm2_all) if rank_cap is not None else 0.0,
    )


def save_adapter(peft_model: PeftModel, adapter_name: str, directory: str | Path) -> Path:
    """Write one adapter as PEFT files (adapter_model.safetensors, adapter_config.json) in `directory`.

    The config carries the adapter's real r and lora_alpha (a fused offline adapter has
    r = lora_alpha = its grown rank), so loading reproduces the same dW bit for bit.
    """
    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        peft_model.save_pretrained(tmp, selected_adapters=[adapter_name])
        saved = Path(tmp) / adapter_name if adapter_name != "default" else Path(tmp)
        for name in ("adapter_model.safetensors", "adapter_config.json"):
            shutil.move(saved / name, directory / name)
    return directory


def load_adapter(base_model: nn.Module, directory: str | Path, adapter_name: str) -> PeftModel:
    """Load a saved adapter onto a plain module (wrapped in place) or onto an existing PeftModel.

    The "online" adapter comes back trainable, any other frozen; both adapters are made active.
    """
    was_training = base_model.training
    kwargs = dict(is_trainable=adapter_name == ONLINE, strict_adapter_check="error")
    if isinstance(base_model, PeftModel):
        base_model.load_adapter(str(directory), adapter_name, **kwargs)
        peft_model = base_model
    else:
        peft_model = PeftModel.from_pretrained(
            base_model, str(directory), adapter_name=adapter_name, **kwargs
        )
    peft_model.train(was_training)  # PEFT switches to eval() when loading a frozen adapter
    _lora_layers(peft_model)
    _arrange(peft_model)
    return peft_model


def merge_into_base(peft_model: PeftModel, adapter_names: tuple[str, ...] = (OFFLINE,)) -> nn.Module:
    """A plain copy of the base model with the named adapters merged; the input is untouched.

    The default is W_deploy = W_base + dW_offline of the paper: an online adapter still in
    training is not merged. (OFFLINE, ONLINE) gives the model the online adapter trained on.
    """
    clone = copy.deepcopy(peft_model)
    names = [n for n in adapter_names if n in clone.peft_config]
    if not names:
        return clone.unload()
    return clone.merge_and_unload(safe_merge=True, adapter_names=names)


def adapter_parameter_count(peft_model: PeftModel, adapter_name: str) -> int:
    """Number of scalars in one adapter's A and B matrices."""
    return sum(
        layer.lora_A[adapter_name].weight.numel() + layer.lora_B[adapter_name].weight.numel()
        for _, layer in _lora_layers(peft_model)
        if adapter_name in layer.lora_A
    )


def layer_names(peft_model: PeftModel) -> list[str]:
    """The adapted layers' names in the base model (the keys of `dense_deltas`, `fuse(alphas=)`)."""
    return [name for name, _ in _lora_layers(peft_model)]


def _lora_layers(peft_model: PeftModel) -> list[tuple[str, LoraLinear]]:
    """(name in the base model, layer) for every LoRA-wrapped layer; only nn.Linear is supported."""
    layers = []
    for name, module in peft_model.base_model.model.named_modules():
        if isinstance(module, LoraLayer):
            if not isinstance(module, LoraLinear):
                kind = type(module).__name__
                raise TypeError(f"layer {name!r} is a {kind}; only nn.Linear targets are supported")
            layers.append((name, module))
    return layers


def _arrange(peft_model: PeftModel) -> None:
    """Activate offline and online (those present); only online parameters require grad."""
    active = [n for n in (OFFLINE, ONLINE) if n in peft_model.peft_config]
    peft_model.base_model.set_adapter(active)  # marks every active adapter trainable ...
    peft_model.active_adapter = active[-1]  # PeftModel's own single-name record, read by its forward
    for param in peft_model.parameters():
        param.requires_grad_(False)  # ... so set trainability explicitly
    for _, layer in _lora_layers(peft_model):
        if ONLINE in layer.lora_A:
            layer.lora_A[ONLINE].weight.requires_grad_(True)
            layer.lora_B[ONLINE].weight.requires_grad_(True)


def _install_offline(peft_model: PeftModel, factors: Factors) -> None:
    """Replace both adapters by one "offline" adapter with the given (B, A) per layer, scaling 1."""
    width = max(b.shape[1] for b, _ in factors.values())
    for name in (ONLINE, OFFLINE):
        if name in peft_model.peft_config:
            peft_model.delete_adapter(name)
    peft_model.add_adapter(OFFLINE, LoraConfig(
        r=width, lora_alpha=float(width), lora_dropout=0.0, bias="none",  # scaling = alpha / r = 1
        target_modules="(?:" + "|".join(re.escape(n) for n in factors) + ")",  # exactly these layers
    ))
    layers = dict(_lora_layers(peft_model))
    with torch.no_grad():
        for name, (b, a) in factors.items():
            pad = width - b.shape[1]
            new_b, new_a = layers[name].lora_B[OFFLINE].weight, layers[name].lora_A[OFFLINE].weight
            new_b.copy_(nn.functional.pad(b, (0, pad)))
            new_a.copy_(nn.functional.pad(a, (0, 0, 0, pad)))
    _arrange(peft_model)


def _truncate(b: torch.Tensor, a: torch.Tensor, cap: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Balanced factors of the best rank-<=cap approximation of b @ a (SVD of QR cores)."""
    qb, rb = torch.linalg.qr(b)
    qa, ra = torch.linalg.qr(a.T)
    u, s, vh = torch.linalg.svd(rb @ ra.T)  # b @ a = (qb u) diag(s) (vh qa^T)
    k = min(cap, s.numel())
    root = s[:k].sqrt()
    return (qb @ u[:, :k]) * root, root[:, None] * (vh[:k] @ qa.T)


def _relative(err2: float, norm2: float) -> float:
    """sqrt(err2 / norm2), 0 for a zero reference."""
    return (err2 / norm2) ** 0.5 if norm2 > 0 else 0.0
