"""Sequential boundary test against the fixed budget, simulated on the measured base-policy SRs.

    python -m bench.sequential [--budget 30] [--batch 8] [--trials 20000] [--seed 0] [--uniform]
                               [--delta 0.15] [--alpha 0.05]

Each trial draws a true success probability p (one of the measured settings' SRs, or p ~ U(0, 1)
with --uniform), simulates a stream of `budget` Bernoulli(p) episodes, and runs both rules on the
same stream: the sequential rule (`sentinel.sequential`, batch by batch, on a prefix) and the
fixed rule (all `budget` episodes, class of the point estimate). The true class is p's own.

Prints one line per p bin, the exact values for the measured SRs (enumeration, no sampling),
then a JSON line with `episode_fraction` (mean episodes used / budget, target <= 0.5),
`misclassification` (sequential class != class of p, target <= 0.05), `fixed_misclassification`
(the same for the fixed rule), `agreement_with_fixed` (same class as the fixed rule on the same
stream), `misclassification_outside_zone` (trials with p at least delta from both thresholds)
and `worst_error_outside_zone` (exact maximum over p outside the zones, the controlled rate).
"""
from __future__ import annotations

import argparse
import json

import numpy as np

from sentinel.config import RolloutConfig
from sentinel.sequential import ALPHA, DELTA, SequentialRule, classify

# Successes of 30 episodes per setting of the committed base policy (the Sentinel W_base) on the
# 19 settings of envs/grids/default.yaml (docs/results.md prints such rates rounded, 0.87 = 26/30).
MEASURED_SUCCESSES = {
    "pick_nominal": 26, "pick_small_cube": 1, "pick_tight_goal": 3, "pick_distractor": 22,
    "pick_wide_spawn_heavy": 11, "pick_qpos_noise": 2, "pick_disturbed": 26, "pick_large_cube_noisy": 1,
    "push_nominal": 30, "push_tight_goal": 27, "push_distractor_noisy": 24, "push_wide_spawn_disturbed": 21,
    "pull_nominal": 28, "pull_tight_goal": 30, "pull_distractor_qpos_noise": 17, "stack_nominal": 13,
    "stack_small_cube": 0, "stack_wide_spawn": 3, "stack_qpos_noise_disturbed": 2,
}
MEASURED_SR = [k / 30 for k in MEASURED_SUCCESSES.values()]


def simulate(rule: SequentialRule, p: np.ndarray, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Both rules on one stream of `rule.max_episodes` outcomes per trial."""
    budget = rule.max_episodes
    streams = rng.random((len(p), budget)) < p[:, None]
    seq, used = zip(*(rule.run(s) for s in streams))
    fixed = [classify(int(s.sum()), budget, rule.tau_low, rule.tau_high) for s in streams]
    truth = [classify(x, 1, rule.tau_low, rule.tau_high) for x in p]
    return {"seq": np.array(seq), "used": np.array(used), "fixed": np.array(fixed), "truth": np.array(truth)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.sequential", description=__doc__.split("\n\n")[0])
    ap.add_argument("--budget", type=int, default=30, help="fixed budget = the sequential rule's cap")
    ap.add_argument("--batch", type=int, default=RolloutConfig().envs_per_worker,
                    help="episodes per look: the K envs a worker runs side by side (rollout.envs_per_worker)")
    ap.add_argument("--trials", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--uniform", action="store_true", help="draw p ~ U(0, 1) instead of the measured SRs")
    ap.add_argument("--delta", type=float, default=DELTA, help="indifference half-width")
    ap.add_argument("--alpha", type=float, default=ALPHA, help="error rate of each SPRT")
    args = ap.parse_args(argv)
    rule = SequentialRule(delta=args.delta, alpha=args.alpha, batch=args.batch, max_episodes=args.budget)
    rng = np.random.default_rng(args.seed)
    p = rng.random(args.trials) if args.uniform else rng.choice(MEASURED_SR, size=args.trials)
    r = simulate(rule, p, rng)
    wrong, fixed_wrong = r["seq"] != r["truth"], r["fixed"] != r["truth"]
    bins = np.minimum(np.floor(p * 20), 19) / 20 if args.uniform else p
    for b in np.unique(bins):
        m = bins == b
        label = f"p in [{b:.2f}, {b + 0.05:.2f})" if args.uniform else f"p = {b:.3f}"
        print(f"{label}: {m.sum():5d} trials, {r['used'][m].mean():5.1f} episodes, misclassification "
              f"{wrong[m].mean():.3f} (fixed {fixed_wrong[m].mean():.3f})")
    if not args.uniform:
        ocs = [rule.operating_characteristic(x) for x in MEASURED_SR]
        frac = np.mean([e for _, e in ocs]) / args.budget
        mis = np.mean([1 - pr[classify(x, 1, rule.tau_low, rule.tau_high)] for x, (pr, _) in zip(MEASURED_SR, ocs)])
        print(f"exact over the {len(MEASURED_SR)} measured SRs: episode_fraction {frac:.3f}, "
              f"misclassification {mis:.4f}")
    zone = np.minimum(abs(p - rule.tau_low), abs(p - rule.tau_high)) < rule.delta
    out = {
        "episode_fraction": round(float(r["used"].mean()) / args.budget, 4),
        "misclassification": round(float(wrong.mean()), 4),
        "fixed_misclassification": round(float(fixed_wrong.mean()), 4),
        "agreement_with_fixed": round(float((r["seq"] == r["fixed"]).mean()), 4),
        "misclassification_outside_zone": round(float(wrong[~zone].mean()), 4) if (~zone).any() else None,
        "worst_error_outside_zone": round(rule.worst_error(), 4),
        "budget": args.budget, "batch": args.batch, "trials": args.trials, "seed": args.seed,
        "delta": args.delta, "alpha": args.alpha,
        "distribution": "uniform" if args.uniform else "measured_base_default_grid",
    }
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
