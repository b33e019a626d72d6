"""The promotion gate's operating characteristic, simulated (sentinel/noninferiority.py).

    python -m bench.gate [--reps 20000] [--steps 3,4,8,12,24,48,96] [--q 0,0.02,0.05,0.1,0.15,0.2,0.25,0.3]

For each look step (pairs added per look: mastered settings x `gate.batch`) and pooled discordance
q: P(promote) of a candidate with no true change, P(reject) of one that loses `gate.delta`, and the
mean pairs each uses, with the `GateConfig` defaults. Prints a table, then one JSON line with the
worst case over the steps at each q (the figures docs/concepts.md quotes).
"""
from __future__ import annotations

import argparse
import json

from sentinel.config import GateConfig
from sentinel.noninferiority import Q_MAX, operating_characteristic
from sentinel.secl.gate import rule as gate_rule


def floats(text: str) -> list[float]:
    return [float(x) for x in text.split(",") if x]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.gate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=20_000, help="simulated candidates per cell")
    ap.add_argument("--steps", default="3,4,8,12,24,48,96", help="pairs per look, comma-separated")
    ap.add_argument("--q", default="0,0.02,0.05,0.1,0.15,0.2,0.25,0.3", help="pooled discordances")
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
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
