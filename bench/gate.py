"""The promotion gate's operating characteristic, simulated (sentinel/noninferiority.py).

    python -m bench.gate [--reps 20000] [--steps 3,4,8,12,24,48,96] [--q 0,0.02,0.05,0.1,0.15,0.2,0.25,0.3]
                         [--family-reps 400]

For each look step (pairs added per look: mastered settings x `gate.batch`) and pooled discordance
q: P(promote) of a candidate with no true change, P(reject) of one that loses `gate.delta`, and the
mean pairs each uses, with the `GateConfig` defaults. Prints a table, then one JSON line with the
worst case over the steps at each q (the figures docs/concepts.md quotes).

With `--family-reps N`, also the task-family rule (`gate.families: harm`) on a frontier round's
layout (`FAMILY_LAYOUT`: four families, 60 or 30 pairs a setting): P(reject) of a candidate with no
true change in any family, and of one whose stacking loses a share of its deployed successes, at
each q (every pair discordant with probability q, split evenly; the settings' SRs drawn uniformly
in [0.2, 0.9]); the JSON line gets `families`.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import pandas as pd

from sentinel.config import GateConfig
from sentinel.noninferiority import Q_MAX, operating_characteristic
from sentinel.secl import gate
from sentinel.secl.gate import rule as gate_rule

FAMILY_LAYOUT = {"pick_cube": [60, 60, 60, 60, 30, 30, 30], "push_cube": [30] * 5, "pull_cube": [30] * 2,
                 "stack_cube": [60, 30, 30]}
"""Pairs per setting of each family in a frontier round's verdict: boundary settings at 60, the
others at the grid's 30 (the shape of the 10-round frontier run's rounds)."""


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def family_rejection(q: float, loss: float, reps: int, seed: int = 0, layout: dict | None = None,
                     cfg: GateConfig | None = None, boot: int = 2000) -> float:
    """P(reject) of `gate.families: harm` over `reps` simulated rounds: each pair discordant with
    probability q (gained or lost, evenly), else both succeed with the setting's SR; then the
    'stack_cube' family's candidate loses each deployed success with probability `loss`."""
    layout = layout or FAMILY_LAYOUT
    cfg = cfg or GateConfig(families="harm")
    rng = np.random.default_rng(seed)
    fam = {f"{f}/{i}": f for f, ns in layout.items() for i in range(len(ns))}
    rejected = 0
    for _ in range(reps):
        parts = []
        for f, ns in layout.items():
            for i, n in enumerate(ns):
                disc, up, same = rng.random(n) < q, rng.random(n) < 0.5, rng.random(n) < rng.uniform(0.2, 0.9)
                before, after = np.where(disc, ~up, same), np.where(disc, up, same)
                if f == "stack_cube" and loss:
                    after = after & ~(before & (rng.random(n) < loss))
                parts.append(pd.DataFrame({"setting": f"{f}/{i}", "seed": np.arange(n), "before": before.astype(int),
                                           "after": after.astype(int)}))
        rows = [v.as_dict() for v in gate.family_verdicts(pd.concat(parts), fam, cfg, boot)]
        rejected += gate.harmed(rows, cfg) is not None
    return rejected / reps


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.gate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=20_000, help="simulated candidates per cell")
    ap.add_argument("--steps", default="3,4,8,12,24,48,96", help="pairs per look, comma-separated")
    ap.add_argument("--q", default="0,0.02,0.05,0.1,0.15,0.2,0.25,0.3", help="pooled discordances")
    ap.add_argument("--family-reps", type=int, default=0, help="simulated rounds per cell of the family rule (0: skip)")
    ap.add_argument("--family-losses", default="0.15,0.3", help="shares of stacking's successes lost")
    args = ap.parse_args(argv)
    cfg = GateConfig()
    rule = gate_rule(cfg)
    steps, qs = [int(s) for s in args.steps.split(",")], floats(args.q)
    print(f"gate: delta {cfg.delta}, alpha {cfg.alpha}, beta {cfg.beta}, pairs {cfg.min_pairs}..{cfg.max_pairs}, "
          f"cap_split {cfg.cap_split}; {args.reps} simulated candidates per cell")
    print(f"{'step':>5s} {'q':>5s} {'P(promote|0)':>13s} {'pairs':>6s} {'P(reject|-d)':>13s} {'pairs':>6s}")
    worst: dict[str, dict] = {}
    for q in qs:
        for step in steps:
            same = operating_characteristic(rule, 0.0, q, step, args.reps)
            lose = operating_characteristic(rule, -cfg.delta, q, step, args.reps) if q >= cfg.delta else None
            print(f"{step:5d} {q:5.2f} {same['p_promote']:13.3f} {same['mean_pairs']:6.0f} "
                  + (f"{1 - lose['p_promote']:13.3f} {lose['mean_pairs']:6.0f}" if lose else f"{'-':>13s} {'-':>6s}"))
            w = worst.setdefault(f"{q:g}", {"p_promote_no_change": 1.0, "p_reject_loss": None,
                                            "pairs_no_change": [1e9, 0.0]})
            w["p_promote_no_change"] = min(w["p_promote_no_change"], round(same["p_promote"], 4))
            w["pairs_no_change"] = [min(w["pairs_no_change"][0], round(same["mean_pairs"])),
                                    max(w["pairs_no_change"][1], round(same["mean_pairs"]))]
            if lose:
                r = round(1 - lose["p_promote"], 4)
                w["p_reject_loss"] = r if w["p_reject_loss"] is None else min(w["p_reject_loss"], r)
    out = {"q_max": Q_MAX, "reps": args.reps, "steps": steps, "worst_by_q": worst}
    if args.family_reps:
        losses = floats(args.family_losses)
        print(f"gate.families 'harm', family_alpha {cfg.family_alpha:g}, {args.family_reps} simulated rounds per cell; "
              f"layout {FAMILY_LAYOUT}")
        heads = [f"P(reject|-{x:g})" for x in losses]
        print(f"{'q':>5s} {'P(reject|0)':>12s} " + " ".join(f"{h:>15s}" for h in heads))
        fams = {}
        for q in [q for q in qs if q > 0]:
            cell = {"no_change": family_rejection(q, 0.0, args.family_reps)}
            cell |= {f"loss_{x:g}": family_rejection(q, x, args.family_reps) for x in losses}
            fams[f"{q:g}"] = {k: round(v, 4) for k, v in cell.items()}
            print(f"{q:5.2f} {cell['no_change']:12.3f} " + " ".join(f"{cell[f'loss_{x:g}']:15.3f}" for x in losses))
        out["families"] = {"reps": args.family_reps, "by_q": fams}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
