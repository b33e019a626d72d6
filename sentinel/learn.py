"""The two learning stages: pretraining W_base, and one SECL round's adapter work.

pretrain_base:         EC-Gen episodes -> SentinelPolicy, L_DCoT (all weights train)
train_online_adapter:  boundary successes -> online LoRA on W_base + Delta W_offline (frozen),
                       loss = L_flow + beta * L_ortho (OC-Adapter); only the online adapter trains;
                       or, on rollouts with advantages (successes and failures), FPO's clipped
                       ratio objective + beta * L_ortho
fuse_into_checkpoint:  Delta W_offline <- alpha Delta W_offline + (1 - alpha) Delta W_online,
                       saved as the next checkpoint (the reasoner's layers at an alpha of their own)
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
from sentinel.data import balanced_by, build_dataset, lagged_memory_rows, vocabulary_texts, weighted_rows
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
    before the action expert trains, so the context of a row never changes during training).
    `extra` holds further per-row tensors that batches carry (FPO's advantages, draws, old losses)."""

    def __init__(self, core: SentinelPolicy, data, batch: int = 512):
        ctx = []
        with torch.no_grad():
            for i in range(0, len(data), batch):
                b = data.batch(torch.arange(i, min(i + batch, len(data))))
                feats, _ = core.encode(b["state"], core.prefix_tokens(b["instr"], b["mem_out"]))
                ctx.append(core.act_context(feats, b["status"]))
        self.ctx, self.actions, self.action_mask = torch.cat(ctx), data.actions, data.action_mask
        self.weight = data.weight  # None: uniform rows
        self.extra: dict[str, torch.Tensor] = {}

    def __len__(self) -> int:
        return self.ctx.shape[0]

    def sample(self, batch_size: int, generator: torch.Generator, groups: int | None = None) -> dict:
        idx = (torch.randint(len(self), (batch_size,), generator=generator) if self.weight is None
               else weighted_rows(self.weight, batch_size, generator))
        return {"ctx": self.ctx[idx], "actions": self.actions[idx], "action_mask": self.action_mask[idx],
                **{k: v[idx] for k, v in self.extra.items()}}


def row_flow_loss(expert: nn.Module, ctx: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor,
                  noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """Each row's flow-matching loss (B,) over its fixed draws: noise (B, M, chunk, 4), t (B, M)."""
    B, M = t.shape
    a = actions[:, None].expand(B, M, *actions.shape[1:])
    x_t = (1 - t)[..., None, None] * noise + t[..., None, None] * a
    v = expert(ctx.repeat_interleave(M, 0), x_t.flatten(0, 1), t.flatten()).view_as(a)
    err = (v - (a - noise)).pow(2).mean(-1)                          # (B, M, chunk)
    m = mask[:, None].expand_as(err)
    return (err * m).sum((1, 2)) / m.sum((1, 2)).clamp_min(1.0)


def balanced_advantage(advantage: torch.Tensor, episode: torch.Tensor) -> torch.Tensor:
    """Row weights whose sum over an episode's rows is its advantage (times the mean rows per
    episode), so a long failure weighs no more than a short success: with whole starts kept,
    they sum to 0 over every start and over the dataset. Raw per-row advantages would let
    failures, which run to the step limit, outweigh the successes of the same start."""
    counts = torch.bincount(episode).to(advantage.dtype)
    return advantage * (len(advantage) / (len(counts) * counts[episode]))


class FPOLoss(nn.Module):
    """Flow Policy Optimization's clipped objective on precomputed contexts: the ratio of a row is
    exp(L_old - L_new) of its flow-matching loss on fixed (noise, time) draws, L_old from the
    deployed model (the online adapter starts at zero, so the model at step 0 is the old one);
    loss = -mean(min(r A, clip(r, 1 - eps, 1 + eps) A)). Successes (A > 0) are pulled in and
    failures (A < 0) pushed away, each only until its ratio leaves the clip range. `advantage`
    is per row (`balanced_advantage`: each episode's rows share its advantage by their count)."""

    def __init__(self, model: nn.Module, rows: ContextRows, advantage: torch.Tensor, clip: float, draws: int,
                 seed: int = 0, batch: int = 512):
        super().__init__()
        self.model, self.clip = model, clip
        g = torch.Generator().manual_seed(seed)
        n = len(rows)
        rows.extra["advantage"] = advantage.to(rows.ctx.dtype)
        rows.extra["noise"] = torch.randn((n, draws, *rows.actions.shape[1:]), generator=g, dtype=rows.ctx.dtype)
        rows.extra["t"] = torch.rand((n, draws), generator=g, dtype=rows.ctx.dtype)
        expert = core_policy(model).expert
        with torch.no_grad():
            rows.extra["l_old"] = torch.cat([
                row_flow_loss(expert, rows.ctx[i:i + batch], rows.actions[i:i + batch], rows.action_mask[i:i + batch],
                              rows.extra["noise"][i:i + batch], rows.extra["t"][i:i + batch])
                for i in range(0, n, batch)])

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        l_new = row_flow_loss(core_policy(self.model).expert, batch["ctx"], batch["actions"], batch["action_mask"],
                              batch["noise"], batch["t"])
        ratio = torch.exp(batch["l_old"] - l_new)
        adv = batch["advantage"]
        obj = torch.minimum(ratio * adv, ratio.clamp(1 - self.clip, 1 + self.clip) * adv)
        clipped = ((ratio - 1).abs() > self.clip).float().mean()
        return -obj.mean(), {"flow_loss": float(l_new.detach().mean()), "fpo_objective": float(obj.detach().mean()),
                             "ratio": float(ratio.detach().mean()), "clip_fraction": float(clipped)}


class ActionLoss(nn.Module):
    """L_flow of the (adapted) action expert on precomputed contexts."""

    def __init__(self, model: nn.Module):
        super().__init__()
        self.model = model

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        loss = core_policy(self.model).flow_loss(batch["ctx"], batch["actions"], batch["action_mask"])
        return loss, {"flow_loss": float(loss.detach())}


def train_online_adapter(checkpoint: str | Path, episodes: Sequence, lora_cfg: LoraConfig,
                         train_cfg: TrainConfig, beta: float, log_fn: LogFn | None = None,
                         progress=print, rows: str = "every_step", objective: str = "flow",
                         clip: float = 0.2, draws: int = 4) -> tuple[nn.Module, dict[str, float]]:
    """Online adapter trained on `episodes` with the orthogonality penalty to the offline one
    (`rows`: `CollectConfig.rows`). `objective='flow'`: L_flow on every row (the episodes are
    successes); 'fpo': FPO's clipped objective on episodes that carry advantages (the 'advantage'
    collection; lora.scope 'action')."""
    if objective not in ("flow", "fpo"):
        raise ValueError(f"train_online_adapter: objective must be 'flow' or 'fpo', got {objective!r}")
    carry = [getattr(ep, "advantage", None) is not None for ep in episodes]
    if objective == "flow" and any(carry):
        raise ValueError("train_online_adapter: these episodes carry advantages (failures among them); "
                         "train them with objective 'fpo', not by imitation")
    if objective == "fpo" and not all(carry):
        raise ValueError("train_online_adapter: objective 'fpo' needs an advantage on every episode "
                         "(collect.strategy 'advantage')")
    if objective == "fpo" and lora_cfg.scope != "action":
        raise ValueError(f"train_online_adapter: objective 'fpo' needs lora.scope 'action', got {lora_cfg.scope!r}")
    torch.manual_seed(train_cfg.seed)
    model = load_for_training(checkpoint)
    spec = lora_spec(lora_cfg, core_policy(model))
    if isinstance(model, SentinelPolicy):
        model = adapters.attach(model, spec)      # round 1: no offline adapter yet
    else:
        adapters.add_online(model, spec)          # next to the frozen offline adapter
    core = model.get_base_model()
    data = build_dataset(episodes, core.tokenizer, core.cfg, rows=rows)
    if lag := getattr(train_cfg, "memory_lag", 0):  # AdapterTrainConfig
        n = len(data)
        data = lagged_memory_rows(data, lag)
        if progress:
            progress(f"train.memory_lag {lag}: {len(data) - n} rows with a lagging memory beside {n}")
    if getattr(train_cfg, "balance", "rows") == "setting":  # AdapterTrainConfig
        data.weight = setting_weights(episodes, data.episode)

    def ortho() -> tuple[torch.Tensor, dict[str, float]]:
        l_ortho = adapters.ortho_loss(model)
        return beta * l_ortho, {"l_ortho": float(l_ortho.detach())}

    if lora_cfg.scope == "action":
        core.eval()
        ctx_rows = ContextRows(core, data)
        loss = (FPOLoss(model, ctx_rows, balanced_advantage(data.advantage, data.episode), clip, draws,
                        seed=train_cfg.seed) if objective == "fpo" else ActionLoss(model))
        metrics = train(loss, ctx_rows, train_cfg, extra_loss=ortho, log_fn=log_fn, progress=progress)
    elif anchor := getattr(train_cfg, "context_anchor", 0.0):  # AdapterTrainConfig
        core.eval()
        rows_ = AnchoredRows(data, ContextRows(core, data).ctx)  # the online adapter is still 0: the deployed model's
        loss = AnchoredLoss(model, anchor, rows_.scale, getattr(train_cfg, "encoder_rows", None))
        metrics = train(loss, rows_, train_cfg, extra_loss=ortho, log_fn=log_fn, progress=progress)
    else:
        metrics = train(model, data, train_cfg, extra_loss=ortho, log_fn=log_fn, progress=progress)
    return model, metrics


class AnchoredRows:
    """Training rows with each row's action context under the deployed model (`train.context_anchor`)."""

    def __init__(self, data, anchor: torch.Tensor):
        self.data, self.anchor = data, anchor
        self.scale = float(anchor.pow(2).mean())

    def __len__(self) -> int:
        return len(self.data)

    def sample(self, batch_size: int, generator: torch.Generator, groups: int | None = None) -> dict:
        idx = self.data.sample_rows(batch_size, generator, groups)
        return self.data.batch(idx) | {"anchor": self.anchor[idx]}


class AnchoredLoss(nn.Module):
    """The policy's loss plus `weight` x the mean squared move of the rows' action context from the
    deployed model's, over its mean square (`train.context_anchor`): the encoder learns the
    thoughts of state-labelled rows while what the action expert reads stays where it was.

    `encoder_rows` (`train.encoder_rows`): only that many rows of each batch, spread evenly over it
    (so over its memory groups), run through the trainable encoder (the reasoner's losses, the anchor
    and their flow loss); the other rows train the action expert on their deployed contexts, which the
    anchor keeps close to the live ones. L_flow stays the mean over every row of the batch."""

    def __init__(self, model: nn.Module, weight: float, scale: float, encoder_rows: int | None = None):
        super().__init__()
        self.model, self.weight, self.scale, self.encoder_rows = model, weight, scale, encoder_rows

    def forward(self, batch: dict) -> tuple[torch.Tensor, dict[str, float]]:
        core = core_policy(self.model)
        n = len(batch["anchor"])
        e = min(self.encoder_rows or n, n)
        live = torch.arange(e) * n // e if e < n else None
        sub = batch if live is None else {k: v[live] for k, v in batch.items()}
        l_flow, aux, metrics, ctx = core.loss_terms(sub)
        if live is not None:
            rest = torch.ones(n, dtype=torch.bool)
            rest[live] = False
            l_rest = core.flow_loss(batch["anchor"][rest], batch["actions"][rest], batch["action_mask"][rest])
            l_flow = (e * l_flow + (n - e) * l_rest) / n
            metrics["flow_loss"] = float(l_flow.detach())
        drift = (ctx - sub["anchor"]).pow(2).mean() / self.scale
        loss = l_flow + core.cfg.reason_weight * aux + self.weight * drift
        return loss, metrics | {"context_drift": float(drift.detach())}


def setting_weights(episodes: Sequence, episode_of_row: torch.Tensor) -> torch.Tensor:
    """`train.balance: setting`: row weights under which each setting of `episodes` (its `setting`
    attribute) is drawn equally often (`data.balanced_by`)."""
    names = [getattr(ep, "setting", None) for ep in episodes]
    if None in names:
        raise ValueError("train.balance: 'setting' needs episodes that name their setting (SECL rollouts)")
    index = {n: i for i, n in enumerate(sorted(set(names)))}
    return balanced_by(torch.tensor([index[n] for n in names])[episode_of_row])


def load_with_online(checkpoint: str | Path, online_dir: str | Path) -> nn.Module:
    """W_base + Delta W_offline (frozen) + a trained online adapter, ready to fuse."""
    return adapters.load_adapter(load_for_training(checkpoint), online_dir, "online")


def fuse_into_checkpoint(checkpoint: str | Path, model: nn.Module, alpha: float, rank_cap: int | None,
                         out_dir: str | Path, round_: int, rule: str = "ema",
                         reasoner_alpha: float | None = None) -> tuple[Path, adapters.FuseReport]:
    """Delta W_offline <- alpha Delta W_offline + (1 - alpha) Delta W_online (rule "ema"), or
    Delta W_offline + (1 - alpha) Delta W_online (rule "residual"), saved as the next checkpoint.
    `reasoner_alpha` (None: `alpha`) is the alpha of every adapted layer outside the action expert
    (the encoder, the status monitor, the thought head: `reasoner_layers`)."""
    alphas = None if reasoner_alpha is None else dict.fromkeys(reasoner_layers(model), reasoner_alpha)
    report = adapters.fuse(model, alpha, rank_cap, rule, alphas)
    return save_round(checkpoint, model, out_dir, round_), report


def reasoner_layers(peft_model: nn.Module) -> list[str]:
    """The adapted layers outside the action expert E_act (`expert.*`): what `lora.scope` 'all' adds."""
    return [n for n in adapters.layer_names(peft_model) if not n.startswith("expert.")]


def save_with_online_merged(checkpoint: str | Path, online_dir: str | Path, out_dir: str | Path, round_: int) -> Path:
    """W_base + Delta W_offline + Delta W_online merged into one plain checkpoint: the model the
    online adapter was trained in, before EMA fusion (a diagnostic: what did training learn?)."""
    merged = adapters.merge_into_base(load_with_online(checkpoint, online_dir), (adapters.OFFLINE, adapters.ONLINE))
    return save_base(merged, out_dir, round_)
