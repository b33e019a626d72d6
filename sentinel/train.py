"""Training loop shared by pretraining (all policy weights) and SECL (online adapter only).

`train_step` is one optimisation step and returns its metrics; `train` loops it with a cosine
schedule, calls `log_fn(metrics, step)` every `log_every` steps (the flows pass an MLflow
logger) and can checkpoint/resume (`ckpt_path`), so a 2-step run resumed to 4 steps equals a
4-step run. An `extra_loss` (e.g. beta * L_ortho for the OC-Adapter) is added to the task loss
and its raw value is logged under its own name.
"""
from __future__ import annotations

import math
import os
import time
from collections.abc import Callable
from pathlib import Path

import torch
from torch import nn

from sentinel.config import TrainConfig
from sentinel.data import ChunkDataset

ExtraLoss = Callable[[], tuple[torch.Tensor, dict[str, float]]]
LogFn = Callable[[dict[str, float], int], None]


def make_optimizer(params: list[nn.Parameter], cfg: TrainConfig) -> torch.optim.Optimizer:
    return torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)


def lr_at(step: int, cfg: TrainConfig, warmup: int = 100) -> float:
    warm = min(warmup, max(1, cfg.steps // 10))
    if step < warm:
        return cfg.lr * (step + 1) / warm
    progress = (step - warm) / max(1, cfg.steps - warm)
    return cfg.lr * (0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * progress)))


def train_step(
    model: nn.Module,
    opt: torch.optim.Optimizer,
    batch: dict[str, torch.Tensor],
    extra_loss: ExtraLoss | None = None,
) -> dict[str, float]:
    loss, metrics = model(batch)
    if extra_loss is not None:
        extra, extra_metrics = extra_loss()
        loss = loss + extra
        metrics = {**metrics, **extra_metrics}
    opt.zero_grad(set_to_none=True)
    loss.backward()
    params = [p for g in opt.param_groups for p in g["params"]]
    metrics["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(params, 1.0))
    opt.step()
    metrics["loss"] = float(loss.detach())
    return metrics


def train(
    model: nn.Module,
    data: ChunkDataset,
    cfg: TrainConfig,
    params: list[nn.Parameter] | None = None,
    extra_loss: ExtraLoss | None = None,
    log_fn: LogFn | None = None,
    ckpt_path: Path | None = None,
    progress: Callable[[str], None] | None = print,
) -> dict[str, float]:
    """Run cfg.steps optimiser steps; returns the mean of the last logged window. Bit-reproducible
    for a given thread count (`train_threads`): torch's deterministic algorithms are on while it runs."""
    threads = torch.get_num_threads()
    deterministic = torch.are_deterministic_algorithms_enabled(), torch.is_deterministic_algorithms_warn_only_enabled()
    torch.set_num_threads(train_threads())
    # on more than one thread some CPU backward ops (advanced indexing's index_put with accumulate, per
    # torch's list) otherwise sum in the order the threads finish: tests/test_train_determinism.py
    torch.use_deterministic_algorithms(True, warn_only=True)
    try:
        return _train(model, data, cfg, params, extra_loss, log_fn, ckpt_path, progress)
    finally:
        torch.set_num_threads(threads)
        torch.use_deterministic_algorithms(deterministic[0], warn_only=deterministic[1])


def train_threads() -> int:
    """Threads for training: SECL_TRAIN_THREADS, else every core. Set explicitly because a Dask
    LocalCluster in the same process sets OMP_NUM_THREADS=1, which would leave torch on one
    thread (measured: 1.1 vs 3 steps/s on 2 cores)."""
    return int(os.environ.get("SECL_TRAIN_THREADS", os.cpu_count() or 1))


def _train(model, data, cfg, params, extra_loss, log_fn, ckpt_path, progress) -> dict[str, float]:
    params = params if params is not None else [p for p in model.parameters() if p.requires_grad]
    if not params:
        raise ValueError("train: no trainable parameters")
    opt = make_optimizer(params, cfg)
    gen = torch.Generator().manual_seed(cfg.seed)
    start = 0
    if ckpt_path is not None and Path(ckpt_path).exists():
        state = torch.load(ckpt_path, weights_only=False)
        model.load_state_dict(state["model"], strict=False)
        opt.load_state_dict(state["opt"])
        gen.set_state(state["gen"])
        torch.set_rng_state(state["torch_rng"])
        start = state["step"]
    model.train()
    window: dict[str, list[float]] = {}
    t0 = time.perf_counter()
    for step in range(start, cfg.steps):
        for g in opt.param_groups:
            g["lr"] = lr_at(step, cfg)
        metrics = train_step(model, opt, data.sample(cfg.batch_size, gen, cfg.memory_groups), extra_loss)
        for k, v in metrics.items():
            window.setdefault(k, []).append(v)
        if (step + 1) % cfg.log_every == 0 or step + 1 == cfg.steps:
            means = {k: sum(v) / len(v) for k, v in window.items()}
            means["lr"] = opt.param_groups[0]["lr"]
            if log_fn is not None:
                log_fn(means, step + 1)
            if progress is not None:
                rate = (step + 1 - start) / (time.perf_counter() - t0)
                progress(f"step {step + 1}/{cfg.steps} loss {means['loss']:.4f} ({rate:.1f} steps/s)")
            last, window = means, {}
    if ckpt_path is not None:
        trainable = {n for n, p in model.named_parameters() if p.requires_grad}
        torch.save({"model": {k: v for k, v in model.state_dict().items() if k in trainable},
                    "opt": opt.state_dict(), "gen": gen.get_state(), "torch_rng": torch.get_rng_state(),
                    "step": cfg.steps}, ckpt_path)
    model.eval()
    return last if cfg.steps > start else {}
