"""Fewer action-sampling evaluations: integrators of the flow x steps, paired on the dev seeds.

    python -m bench.solvers [--checkpoint tests/data/smoke_policy] [--variants euler:10,euler:5,midpoint:2,heun:2]
                            [--grid default] [--settings a,b,...] [--episodes 30] [--workers 2]

Each variant `solver:steps` (`rollout.solver`, `rollout.flow_steps`) measures the checkpoint on
the same held-out seeds (evaluation block, seeds 0..) of every setting of the grid (or
`--settings`), paired against the first variant (the training schedule, Euler at
`policy.flow_steps`): pooled SR change, stratified bootstrap 95% interval, exact McNemar. Beside
it, the cost of one sampling call of each variant, timed in this process interleaved (rows = the
worker's K, float64 as the controller runs): `sample_ms`, and its ratio to the first variant's.
A variant keeps SR when its interval contains 0. Last line: one JSON object, `rows` with
`variant`, `evaluations`, `sr`, `diff`, `ci_low`, `ci_high`, `p`, `gained`, `lost`, `sample_ms`,
`sample_ratio`.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import torch

from envs.settings import Setting, load_grid
from sentinel import verdict
from sentinel.boundary import SettingResult
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig
from sentinel.policy import SOLVER_EVALUATIONS


def parse_variants(text: str) -> list[tuple[str, int]]:
    out = []
    for item in text.split(","):
        solver, _, steps = item.partition(":")
        if solver not in SOLVER_EVALUATIONS or not steps.isdigit() or int(steps) < 1:
            raise ValueError(f"--variants: each item is solver:steps with solver one of "
                             f"{', '.join(SOLVER_EVALUATIONS)} and steps >= 1, got {item!r}")
        out.append((solver, int(steps)))
    return out


def _measure(ckpt: str, setting: Setting, episodes: int, solver: str, steps: int) -> SettingResult:
    from sentinel import workers

    return workers.measure_setting(ckpt, setting, episodes, rollout=RolloutConfig(solver=solver, flow_steps=steps))


def sampling_ms(ckpt: str, variants: list[tuple[str, int]], rows: int, repeats: int = 200) -> list[float]:
    """ms per sampling call of each variant on the checkpoint's expert, interleaved so drift hits all alike."""
    from sentinel.checkpoint import load_deployed
    from sentinel.controller import inference_policy

    torch.set_num_threads(1)  # as a worker runs (sentinel/workers.py)
    policy = inference_policy(load_deployed(ckpt), "float64")
    ctx = torch.randn(rows, policy.cfg.d_model, dtype=torch.float64)
    x = torch.randn(rows, policy.cfg.chunk, 4, dtype=torch.float64)
    total = [0.0] * len(variants)
    with torch.inference_mode():
        for _ in range(repeats):
            for i, (solver, steps) in enumerate(variants):
                t0 = time.perf_counter()
                policy.integrate(ctx, x, steps, solver)
                total[i] += time.perf_counter() - t0
    return [1000 * t / repeats for t in total]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.solvers", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--variants", default="euler:10,euler:5,midpoint:2,heun:2")
    ap.add_argument("--grid", default="default")
    ap.add_argument("--settings", default="", help="comma-separated; default: every setting of the grid")
    ap.add_argument("--episodes", type=int, default=None, help="held-out episodes per setting (default: the grid's)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    try:
        variants = parse_variants(args.variants)
    except ValueError as e:
        ap.error(str(e))
    if args.episodes is not None and args.episodes <= 0:
        ap.error(f"--episodes must be > 0, got {args.episodes}")
    grid = load_grid(args.grid)
    names = [n for n in args.settings.split(",") if n] or [s.name for s in grid.settings]
    if bad := [n for n in names if n not in {s.name for s in grid.settings}]:
        ap.error(f"--settings: not in grid {args.grid!r}: {bad}")
    settings = [grid[n] for n in names]
    rollout = RolloutConfig()
    ms = sampling_ms(args.checkpoint, variants, rollout.envs_per_worker)
    t0 = time.time()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futs = {(v, s.name): pool.submit(_measure, args.checkpoint, s, args.episodes or s.episodes, *v)
                for v in variants for s in sorted(settings, key=lambda s: -s.max_episode_steps)}
        results = {v: [futs[(v, s.name)].result() for s in settings] for v in variants}
    ref = results[variants[0]]
    rows = []
    print(f"{len(settings)} settings, paired against {variants[0][0]}:{variants[0][1]} on the same held-out seeds")
    for (solver, steps), t in zip(variants, ms):
        v = verdict.compare(verdict.pair(ref, results[(solver, steps)]), scope=f"{solver}:{steps}")
        rows.append({"variant": f"{solver}:{steps}", "evaluations": SOLVER_EVALUATIONS[solver] * steps,
                     "sr": round(v.sr_after, 4), "diff": round(v.diff, 4), "ci_low": round(v.ci_low, 4),
                     "ci_high": round(v.ci_high, 4), "p": round(v.p_value, 4), "gained": v.gained, "lost": v.lost,
                     "pairs": v.n, "sample_ms": round(t, 4), "sample_ratio": round(t / ms[0], 3)})
        print(f"  {solver}:{steps} ({SOLVER_EVALUATIONS[solver] * steps} evaluations): SR {v.sr_after:.3f}, "
              f"{v.diff:+.3f} [{v.ci_low:+.3f}, {v.ci_high:+.3f}], {v.gained} gained / {v.lost} lost of {v.n}, "
              f"McNemar p = {v.p_value:.3g}; sampling {t:.3f} ms a call ({t / ms[0]:.2f}x)")
    out = {"checkpoint": args.checkpoint, "settings": names, "rows": rows,
           "minutes": round((time.time() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
