"""Boundary selection: the settings the round learns in, those whose SR lies in [tau_low, tau_high].

`selection.rule = sequential` (default): each setting measured on the selection seed namespace
(`envs.seeds.SELECTION`), stopped by an SPRT once its class is decided (sentinel/sequential.py),
so the verdict's held-out seeds never choose the boundary. `fixed`: the SR of the round's measure.
"""
from __future__ import annotations

from envs import seeds
from envs.settings import Setting
from sentinel.boundary import SettingResult, select_boundary
from sentinel.config import LoopConfig
from sentinel.secl import measure
from sentinel.secl.executor import Executor, Model
from sentinel.secl.log import RoundLog
from sentinel.sequential import sequential_boundary


def sequential_rule(cfg: LoopConfig) -> dict:
    """The SPRT's fields for a measure job (its batch is the worker's K)."""
    return {"tau_low": cfg.secl.tau_low, "tau_high": cfg.secl.tau_high, "delta": cfg.selection.delta,
            "alpha": cfg.selection.alpha}


def select(executor: Executor, model: Model, before: list[SettingResult], settings: list[Setting],
           cfg: LoopConfig, log: RoundLog) -> list[str]:
    """The boundary settings' names, in grid order."""
    lo, hi = cfg.secl.tau_low, cfg.secl.tau_high
    if cfg.selection.rule == "fixed":
        boundary = select_boundary(before, lo, hi)
    else:
        results = measure.measure(executor, model, settings, cfg.timeouts.task_s, cfg.rollout, sequential_rule(cfg),
                                  seeds.SELECTION.offset(0, max(s.episodes for s in settings)))
        log.selection_measured(results, sum(s.episodes for s in settings))
        # the class its SPRT decided; the point estimate's only at the cap
        boundary = sequential_boundary(results, lo, hi, cfg.selection.delta, cfg.selection.alpha,
                                       {s.name: s.episodes for s in settings})
    log.boundary(boundary, lo, hi)
    return boundary
