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
from sentinel.policy import SentinelPolicy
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


def lora_spec(cfg: LoraConfig) -> adapters.LoraSpec:
    return adapters.LoraSpec(r=cfg.r, lora_alpha=cfg.lora_alpha, target_modules=list(cfg.target_modules),
                             dropout=cfg.dropout)


def train_online_adapter(checkpoint: str | Path, episodes: Sequence, lora_cfg: LoraConfig,
                         train_cfg: TrainConfig, beta: float, log_fn: LogFn | None = None,
                         progress=print) -> tuple[nn.Module, dict[str, float]]:
    """Online adapter trained on `episodes` with the orthogonality penalty to the offline one."""
    torch.manual_seed(train_cfg.seed)
    model = load_for_training(checkpoint)
    spec = lora_spec(lora_cfg)
    if isinstance(model, SentinelPolicy):
        model = adapters.attach(model, spec)      # round 1: no offline adapter yet
    else:
        adapters.add_online(model, spec)          # next to the frozen offline adapter
    core = model.get_base_model()
    data = build_dataset(episodes, core.tokenizer, core.cfg)

    def ortho() -> tuple[torch.Tensor, dict[str, float]]:
        l_ortho = adapters.ortho_loss(model)
        return beta * l_ortho, {"l_ortho": float(l_ortho.detach())}

    metrics = train(model, data, train_cfg, extra_loss=ortho, log_fn=log_fn, progress=progress)
    return model, metrics


def load_with_online(checkpoint: str | Path, online_dir: str | Path) -> nn.Module:
    """W_base + Delta W_offline (frozen) + a trained online adapter, ready to fuse."""
    return adapters.load_adapter(load_for_training(checkpoint), online_dir, "online")


def fuse_into_checkpoint(checkpoint: str | Path, model: nn.Module, alpha: float, rank_cap: int | None,
                         out_dir: str | Path, round_: int) -> tuple[Path, "adapters.FuseReport"]:
    """Delta W_offline <- alpha Delta W_offline + (1 - alpha) Delta W_online, saved as the next checkpoint."""
    report = adapters.fuse(model, alpha, rank_cap)
    return save_round(checkpoint, model, out_dir, round_), report


def save_with_online_merged(checkpoint: str | Path, online_dir: str | Path, out_dir: str | Path, round_: int) -> Path:
    """W_base + Delta W_offline + Delta W_online merged into one plain checkpoint: the model the
    online adapter was trained in, before EMA fusion (a diagnostic: what did training learn?)."""
    merged = adapters.merge_into_base(load_with_online(checkpoint, online_dir), (adapters.OFFLINE, adapters.ONLINE))
    return save_base(merged, out_dir, round_)
