"""Boundary selection: the settings the round learns in, those whose SR lies in [tau_low, tau_high].

`selection.rule = sequential` (default): each setting measured on the selection seed namespace
(`envs.seeds.selection_offset`: a block of starts per replicate and round), stopped by an SPRT once
its class is decided (sentinel/sequential.py), so the verdict's held-out seeds never choose the
boundary. `fixed`: the SR of the round's measure.
"""
from __future__ import annotations

from collections.abc import Callable

import pandas as pd

from envs import seeds
from envs.settings import Setting
from sentinel import forgetting
from sentinel.boundary import SettingResult, select_boundary
from sentinel.config import LoopConfig
from sentinel.secl import measure
from sentinel.secl.executor import Executor, Model, gather, longest_first
from sentinel.secl.log import RoundLog
from sentinel.sequential import sequential_boundary


def parked(matrix: pd.DataFrame | None, boundaries: dict[int, list[str]] | None, cfg: LoopConfig) -> list[str]:
    """Settings the next round leaves out of its boundary (`frontier.stall_rounds` K > 0): trained in
    each of K promoted rounds in a row (`boundaries`: the lineage's boundary per promoted round) whose
    SR (the matrix, a skipped cell carrying its last SR) rose by less than `frontier.stall_gain` from
    the row before the first of them to the last, parked for the K promoted rounds after that streak.
    The learning potential of PLR, as a rule: the frontier then proposes new settings in their place."""
    k = cfg.frontier.stall_rounds
    if not k or matrix is None or matrix.empty or not boundaries:
        return []
    m = forgetting.carried(matrix)
    rounds = [r for r in m.index if r > 0]  # promoted rounds, oldest first; round 0 is W_base
    out = []
    for name in m.columns:
        trained = [i for i, r in enumerate(rounds) if name in boundaries.get(int(r), [])]
        if len(trained) < k or trained[-1] - trained[-k] != k - 1 or len(rounds) - 1 - trained[-1] >= k:
            continue  # no streak of k, or its parking is over
        first, last = rounds[trained[-k]], rounds[trained[-1]]
        before = m.index[m.index.get_loc(first) - 1]
        if pd.notna(m.at[before, name]) and m.at[last, name] - m.at[before, name] < cfg.frontier.stall_gain - 1e-9:
            out.append(name)
    return out


def capped(boundary: list[str], boundaries: dict[int, list[str]] | None, cap: int,
           keep: list[str] | tuple[str, ...] = ()) -> list[str]:
    """At most `cap` (> 0) of `boundary` (its order kept; `selection.max_boundary`): those in `keep`
    (already collecting), then the never trained, then the least recently trained (`boundaries`:
    the lineage's boundary per promoted round), ties in `boundary`'s order."""
    if not cap or len(boundary) <= cap:
        return list(boundary)
    last = {name: int(r) for r, names in sorted((boundaries or {}).items()) for name in names}
    order = {name: i for i, name in enumerate(boundary)}
    kept = set(sorted(boundary, key=lambda n: (n not in keep, last.get(n, -1), order[n]))[:cap])
    return [n for n in boundary if n in kept]


def sequential_rule(cfg: LoopConfig) -> dict:
    """The SPRT's fields for a measure job (its batch is the worker's K)."""
    return {"tau_low": cfg.secl.tau_low, "tau_high": cfg.secl.tau_high, "delta": cfg.selection.delta,
            "alpha": cfg.selection.alpha}


def select(executor: Executor, model: Model, before: list[SettingResult], settings: list[Setting],
           cfg: LoopConfig, log: RoundLog, parked_: list[str] | tuple[str, ...] = (),
           on_inside: Callable[[Setting], None] | None = None, round_: int = 1) -> list[str]:
    """The boundary settings' names, in grid order, less those in `parked_` (`parked`).

    `on_inside(setting)` (sequential rule): called for each boundary setting as soon as its own
    test has decided "inside", while the others are still measured (the round starts collecting
    there); results are taken in the order they were submitted (longest first). `round_`: the round
    whose block of selection starts the test runs on (`selection.fresh_starts`)."""
    lo, hi = cfg.secl.tau_low, cfg.secl.tau_high
    if cfg.selection.rule == "fixed":
        boundary = select_boundary(before, lo, hi)
    else:
        budgets = {s.name: s.episodes for s in settings}
        first = seeds.selection_offset(cfg.replicate, round_, cfg.selection.fresh_starts)
        futures = measure.submit(executor, model, [(s, first) for s in settings], cfg.rollout, sequential_rule(cfg))
        results: list[SettingResult | None] = [None] * len(settings)
        for i in longest_first([{"setting": s} for s in settings]):  # the order they were submitted in
            (results[i],) = gather([futures[i]], cfg.timeouts.task_s)
            if on_inside is not None and settings[i].name not in parked_ and sequential_boundary(
                    [results[i]], lo, hi, cfg.selection.delta, cfg.selection.alpha, budgets):
                on_inside(settings[i])
        log.selection_measured(results, sum(budgets.values()))
        # the class its SPRT decided; the point estimate's only at the cap
        boundary = sequential_boundary(results, lo, hi, cfg.selection.delta, cfg.selection.alpha, budgets)
    if parked_ and (left := [b for b in boundary if b in parked_]):
        print(f"parked (trained {cfg.frontier.stall_rounds} rounds in a row, SR up less than "
              f"{cfg.frontier.stall_gain}): {', '.join(left)}")
        boundary = [b for b in boundary if b not in parked_]
    log.boundary(boundary, lo, hi)
    return boundary
