"""What a round's measuring schedule costs and how fast it sees forgetting (`schedule.rotate`).

    python -m bench.schedule [--profile frontier] [--set KEY=VALUE ...] [--grid-size 60]
                             [--mastered 0.95] [--drop 0.15] [--episodes 30] [--trials 2000]
                             [--rounds 12] [--seed 0]

A simulation of `sentinel.secl.schedule.plan` itself, round after round, on a grid of
`--grid-size` settings: the default grid's 19 (each at 0.05 or at the mastered SR: outside the
band), then settings the frontier admitted, a share `--in-band` of them still in the band and the
rest learnt to the mastered SR. Every measured setting's SR is drawn as
Binomial(episodes, p) / episodes, fresh each time (independent episodes: the loop's are paired on
the same seeds, whose correlation only makes a drop easier to see, so the detection figures are
conservative). The mastered settings sit at `--mastered`; at a random round one of them drops by
`--drop` for good. Printed, averaged over trials:
- `measured_mean`, `measured_max`: settings a round measures, against the grid size (the cost:
  each measured setting is the deployed model's and the candidate's evaluation episodes and the
  selection test);
- `detect_within`: P(the dropped setting is flagged, i.e. its last measured SR at least
  `schedule.flag_drop` below the mean of its `schedule.reference` measurements before, within k
  rounds of the drop), k = 1..;
- `false_flags_per_round`: mastered settings flagged per round that did not drop (each costs one
  more measurement a round until it recovers, nothing else);
- `cycle`: the rounds within which every setting outside the watched ones is measured once.
The last line is one JSON object.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import pandas as pd

from envs.settings import Setting, load_grid
from sentinel import overrides as ov
from sentinel.config import loop_config
from sentinel.secl import schedule


def synthetic_grid(size: int, mastered: float, in_band: float) -> tuple[list[Setting], dict[str, float]]:
    """`size` settings and the true SR of each (see the module's docstring)."""
    base = list(load_grid("default").settings)
    rng = np.random.default_rng(12345)
    out, sr = [], {}
    for i in range(size):
        s = base[i] if i < len(base) else base[i % len(base)].model_copy(update={"name": f"admitted_{i}"})
        out.append(s)
        if i < len(base):
            sr[s.name] = float(rng.choice([0.05, mastered]))
        else:
            sr[s.name] = float(rng.uniform(0.3, 0.7)) if rng.random() < in_band else mastered
    return out, sr


def simulate(cfg, size: int, mastered: float, drop: float, episodes: int, trials: int, rounds: int,
             seed: int, in_band: float = 0.25) -> dict:
    settings, true_sr = synthetic_grid(size, mastered, in_band)
    names = [s.name for s in settings]
    masters = [n for n in names if true_sr[n] == mastered]
    rng = np.random.default_rng(seed)
    detect = np.zeros(rounds, dtype=int)
    measured, false_flags, missed = [], [], 0
    for _ in range(trials):
        p = dict(true_sr)
        victim, at = masters[rng.integers(len(masters))], int(rng.integers(2, rounds // 2 + 1))
        rows = {0: {n: rng.binomial(episodes, p[n]) / episodes for n in names}}
        found = None
        for k in range(1, rounds + 1):
            if k == at:
                p[victim] = max(0.0, p[victim] - drop)
            plan = schedule.plan(settings, pd.DataFrame.from_dict(rows, orient="index"), k, cfg)
            measured.append(len(plan.active))
            rows[k] = {s.name: rng.binomial(episodes, p[s.name]) / episodes for s in plan.active}
            after = schedule.plan(settings, pd.DataFrame.from_dict(rows, orient="index"), k + 1, cfg)
            false_flags.append(len((set(after.flagged) & set(masters)) - {victim}))
            if k >= at and found is None and victim in after.flagged:
                found = k - at + 1
        if found is None:
            missed += 1
        else:
            detect[found - 1:] += 1
    rest = sum(1 for n in names if not 0.2 - cfg.schedule.margin <= true_sr[n] <= 0.8 + cfg.schedule.margin)
    return {"grid_size": size, "rotate": cfg.schedule.rotate, "full_every": cfg.schedule.full_every,
            "flag_drop": cfg.schedule.flag_drop, "mastered_sr": mastered, "drop": drop, "episodes": episodes,
            "trials": trials, "measured_mean": float(np.mean(measured)), "measured_max": int(np.max(measured)),
            "cycle": schedule.cycle(rest, cfg.schedule.rotate),
            "detect_within": [round(float(d) / trials, 4) for d in detect[: rounds // 2]],
            "missed": missed / trials, "false_flags_per_round": float(np.mean(false_flags))}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ov.add_arguments(ap, ["frontier", "default"], default="frontier")
    ap.add_argument("--grid-size", type=int, default=60)
    ap.add_argument("--mastered", type=float, default=0.95)
    ap.add_argument("--drop", type=float, default=0.15)
    ap.add_argument("--episodes", type=int, default=30)
    ap.add_argument("--in-band", type=float, default=0.25, help="share of the admitted settings still in the band")
    ap.add_argument("--trials", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=12)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = loop_config(args.profile, args.overrides)
    if cfg.schedule.rotate == 0:
        raise SystemExit("bench.schedule: schedule.rotate is 0 (every setting every round); name a profile or "
                         "--set schedule.rotate=R")
    out = simulate(cfg, args.grid_size, args.mastered, args.drop, args.episodes, args.trials, args.rounds, args.seed,
                   args.in_band)
    print(f"grid of {out['grid_size']} settings, rotate {out['rotate']}: {out['measured_mean']:.1f} measured per "
          f"round on average (at most {out['measured_max']}); the rest measured within {out['cycle']} rounds")
    for k, q in enumerate(out["detect_within"], 1):
        print(f"  a {args.drop:.0%} drop from {args.mastered:.2f} flagged within {k} round(s): {q:.1%}")
    print(f"  false flags per round: {out['false_flags_per_round']:.2f}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
