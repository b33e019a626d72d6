"""The two learning stages: pretraining W_base, and one SECL round's adapter work.

pretrain_base:         EC-Gen episodes -> SentinelPolicy, L_DCoT (all weights train)
train_online_adapter:  boundary successes -> online LoRA on W_base + Delta W_offline (frozen),
                       loss = L_flow + beta * L_ortho (OC-Adapter); only the online adapter trains
fuse_into_checkpoint:  Delta W_offline <- alpha Delta W_offline + (1 - alpha) Delta W_online,
                       saved as the next checkpoint
save_with_online_merged: the unfused online model, for the evaluate_online diagnostic
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from sentinel import adapters
from sentinel.checkpoint import load_for_training, save_base, save_round
from sentinel.config import LoraConfig, PolicyConfig, TrainConfig
from sentinel.data import build_dataset, vocabulary_texts
from sentinel.policy import SentinelPolicy, core_policy
from sentinel.tokenizer import Tokenizer
from sentinel.train import LogFn, train


def pretrain_base(episodes: Sequence, instructions: Sequence[str], policy_cfg: PolicyConfig,
                  train_cfg: TrainConfig, out_dir: str | Path, log_fn: LogFn | None = None,
                  progress=print) -> tuple[Path, dict[str, float]]:
    torch.manual_seed(train_cfg.seed)
    tok = Tokenizer.from_texts(list(instructions) + vocabulary_texts(episodes))
    policy = SentinelPolicy(policy_cfg, tok)
    data = build_dataset(episodes, tok, policy_cfg)
    policy.set_normalisation(data.state)
    metrics = train(policy, data, train_cfg, log_fn=log_fn, progress=progress)
    return save_base(policy, out_dir, round_=0), metrics


def lora_spec(cfg: LoraConfig, policy: SentinelPolicy | None = None) -> adapters.LoraSpec:
    """PEFT spec of the online adapter; `scope='action'` names exactly the action expert's
    layers among the targets (full module names of `policy`)."""
    targets = list(cfg.target_modules)
    if cfg.scope == "action":
        if policy is None:
            raise ValueError("lora_spec: scope 'action' needs the policy to resolve layer names")
        # in a later round the layers are already LoRA-wrapped (the offline adapter): the Linear is
        # `<name>.base_layer`, and the adapters' own lora_A / lora_B Linears are not targets
        names = [n.removesuffix(".base_layer") for n, m in policy.named_modules()
                 if isinstance(m, nn.Linear) and ".lora_" not in n]
        targets = [n for n in dict.fromkeys(names) if n.startswith("expert.")
                   and any(n == t or n.endswith("." + t) for t in cfg.target_modules)]
        if not targets:
            raise ValueError(f"lora.target_modules: none of {cfg.target_modules} is a layer of the action expert "
                             f"(scope 'action')")
    return adapters.LoraSpec(r=cfg.r, lora_alpha=cfg.lora_alpha, target_modules=targets, dropout=cfg.dropout)


class ContextRows:
    """SECL rows with the frozen encoder's action context computed once (scope 'action': nothing
    before the action expert trains, so the context of a row never changes during training)."""

    def __init__(self, core: SentinelPolicy, data, batch: int = 512):
        ctx = []
        with torch.no_grad():
            for i in range(0, len(data), batch):
                b = data.batch(torch.arange(i, min(i + batch, len(data))))
                feats, _ = core.encode(b["state"], core.prefix_tokens(b["instr"], b["mem_out"]))
                ctx.append(core.act_context(feats, b["status"]))
        self.ctx, self.actions, self.action_mask = torch.cat(ctx), data.actions, data.action_mask

    def __len__(self) -> int:
        return self.ctx.shape[0]

    def sample(self, batch_size: int, generator: torch.Generator, groups: int | None = None) -> dict:
        idx = torch.randint(len(self), (batch_size,), generator=generator)
        return {"ctx": self.ctx[idx], "actions": self.actions[idx], "action_mask": self.action_mask[idx]}


class ActionLoss(nn.Module):
    """L_flow of the (adapted) action expert on precomputed contexts."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        loss = core_policy(self.model)._flow_loss(batch["ctx"], batch["actions"], batch["action_mask"])
        return loss, {"flow_loss": float(loss.detach())}


def train_online_adapter(checkpoint: str | Path, episodes: Sequence, lora_cfg: LoraConfig,
                         train_cfg: TrainConfig, beta: float, log_fn: LogFn | None = None,
                         progress=print, rows: str = "every_step") -> tuple[nn.Module, dict[str, float]]:
    """Online adapter trained on `episodes` with the orthogonality penalty to the offline one
    (`rows`: `CollectConfig.rows`)."""
    torch.manual_seed(train_cfg.seed)
    model = load_for_training(checkpoint)
    spec = lora_spec(lora_cfg, core_policy(model))
    if isinstance(model, SentinelPolicy):
        model = adapters.attach(model, spec)      # round 1: no offline adapter yet
    else:
        adapters.add_online(model, spec)          # next to the frozen offline adapter
    core = model.get_base_model()
    data = build_dataset(episodes, core.tokenizer, core.cfg, rows=rows)

    def ortho() -> tuple[torch.Tensor, dict[str, float]]:
        l_ortho = adapters.ortho_loss(model)
        return beta * l_ortho, {"l_ortho": float(l_ortho.detach())}

    if lora_cfg.scope == "action":
        core.eval()
        metrics = train(ActionLoss(model), ContextRows(core, data), train_cfg, extra_loss=ortho, log_fn=log_fn,
                        progress=progress)
    else:
        metrics = train(model, data, train_cfg, extra_loss=ortho, log_fn=log_fn, progress=progress)
    return model, metrics


def load_with_online(checkpoint: str | Path, online_dir: str | Path) -> nn.Module:
    """W_base + Delta W_offline (frozen) + a trained online adapter, ready to fuse."""
    return adapters.load_adapter(load_for_training(checkpoint), online_dir, "online")


def fuse_into_checkpoint(checkpoint: str | Path, model: nn.Module, alpha: float, rank_cap: int | None,
                         out_dir: str | Path, round_: int, rule: str = "ema") -> tuple[Path, "adapters.FuseReport"]:
    """Delta W_offline <- alpha Delta W_offline + (1 - alpha) Delta W_online (rule "ema"), or
    Delta W_offline + (1 - alpha) Delta W_online (rule "residual"), saved as the next checkpoint."""
    report = adapters.fuse(model, alpha, rank_cap, rule)
    return save_round(checkpoint, model, out_dir, round_), report


def save_with_online_merged(checkpoint: str | Path, online_dir: str | Path, out_dir: str | Path, round_: int) -> Path:
    """W_base + Delta W_offline + Delta W_online merged into one plain checkpoint: the model the
    online adapter was trained in, before EMA fusion (a diagnostic: what did training learn?)."""
    merged = adapters.merge_into_base(load_with_online(checkpoint, online_dir), (adapters.OFFLINE, adapters.ONLINE))
    return save_base(merged, out_dir, round_)
