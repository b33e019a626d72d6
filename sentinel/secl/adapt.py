"""Adapting the deployed model: train the round's online adapter, fuse it into the offline one.

    train: online LoRA on the round's dataset, L_flow (FPO's clipped objective for `advantage`)
           + beta * L_ortho (sentinel/learn.py), run by the executor (the flow caches it)
    evaluate_online: W_deploy + Delta W_on before fusion (a diagnostic: what did training learn?)
    fuse:  `secl.fusion` ema / residual into Delta W_off: the candidate checkpoint
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from envs import seeds
from sentinel.checkpoint import checkpoint_digest
from sentinel.config import LoopConfig
from sentinel.secl.collect import Dataset
from sentinel.secl.executor import Executor, Model
from sentinel.secl.log import RoundLog


@dataclass
class Candidate:
    checkpoint: str
    digest: str
    artifact_uri: str | None
    fuse_report: dict

    @property
    def model(self) -> Model:
        return Model(self.checkpoint, self.digest, self.artifact_uri)


def training_objective(cfg: LoopConfig) -> dict | None:
    """'advantage' collection keeps failures: its rows train on FPO's objective, never by imitation."""
    if cfg.collect.strategy != "advantage":
        return None
    return {"objective": "fpo", "clip": cfg.collect.clip, "draws": cfg.collect.draws}


def train(executor: Executor, model: Model, dataset: Dataset, cfg: LoopConfig, work: Path, log: RoundLog) -> str:
    """The online adapter's directory (under `work/<dataset digest>/`)."""
    out_dir = Path(work) / dataset.digest
    out_dir.mkdir(parents=True, exist_ok=True)
    train_cfg = cfg.train.model_dump() | {"seed": seeds.train_seed(cfg.train.seed, cfg.replicate)}
    out = executor.train(model, dataset.path, dataset.digest, cfg.lora.model_dump(), train_cfg,
                         cfg.secl.beta, str(out_dir), cfg.collect.rows, training_objective(cfg))
    log.trained(out["history"])
    return out["online_dir"]


def online_model(model: Model, online_dir: str, round_: int, log: RoundLog) -> Model:
    """W_deploy + Delta W_online merged into one checkpoint (no fusion), published by `log` for workers elsewhere."""
    from sentinel import learn

    ckpt = learn.save_with_online_merged(model.checkpoint, online_dir, Path(online_dir).parent / "online_merged",
                                         round_)
    return Model(str(ckpt), checkpoint_digest(ckpt), log.online_policy(str(ckpt)))


def fuse(model: Model, online_dir: str, cfg: LoopConfig, round_: int, log: RoundLog) -> Candidate:
    """The online adapter fused into the offline one (`secl.fusion`, `secl.alpha`, `secl.reasoner_alpha`,
    `secl.rank_cap`)."""
    from sentinel import learn

    merged = learn.load_with_online(model.checkpoint, online_dir)
    ckpt, report = learn.fuse_into_checkpoint(model.checkpoint, merged, cfg.secl.alpha, cfg.secl.rank_cap,
                                              Path(online_dir).parent / "candidate", round_, cfg.secl.fusion,
                                              cfg.secl.reasoner_alpha)
    rep = report.as_dict() if hasattr(report, "as_dict") else dict(vars(report))
    uri = log.fused(rep, online_dir, str(ckpt))
    return Candidate(str(ckpt), checkpoint_digest(ckpt), uri, rep)
