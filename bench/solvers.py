"""Fewer action-sampling evaluations: integrators of the flow x steps (x engine), paired on the dev seeds.

    python -m bench.solvers [--checkpoint tests/data/smoke_policy] [--variants euler:10,euler:5,midpoint:2,heun:2]
                            [--grid default] [--settings a,b,...] [--episodes 30] [--workers 2]
    python -m bench.solvers --variants euler:10,euler:10,euler:10@compiled   # engine parity beside the A/A

Each variant `solver:steps[@engine]` (`rollout.solver`, `rollout.flow_steps`, `rollout.engine`,
default eager) measures the checkpoint on
the same held-out seeds (evaluation block, seeds 0..) of every setting of the grid (or
`--settings`), paired against the first variant (the training schedule, Euler at
`policy.flow_steps`): pooled SR change, stratified bootstrap 95% interval, exact McNemar. Beside
it, the cost of one sampling call of each variant, timed in this process interleaved (rows = the
worker's K, float64 as the controller runs): `sample_ms`, and its ratio to the first variant's.
A variant keeps SR when its interval contains 0. A variant listed twice is an A/A (the
simulator's own discordance: `gained` + `lost` of the repeat); `discordant` is that count for
every variant. Last line: one JSON object, `rows` with `variant`, `evaluations`, `sr`, `diff`,
`ci_low`, `ci_high`, `p`, `gained`, `lost`, `discordant`, `sample_ms`, `sample_ratio`.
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
from sentinel.engine import ENGINES
from sentinel.policy import SOLVER_EVALUATIONS

Variant = tuple[str, int, str]  # solver, steps, engine


def parse_variants(text: str) -> list[Variant]:
    out = []
    for item in text.split(","):
        body, _, eng = item.partition("@")
        solver, _, steps = body.partition(":")
        if solver not in SOLVER_EVALUATIONS or not steps.isdigit() or int(steps) < 1 or eng not in ("", *ENGINES):
            raise ValueError(f"--variants: each item is solver:steps[@engine] with solver one of "
                             f"{', '.join(SOLVER_EVALUATIONS)}, steps >= 1 and engine one of {', '.join(ENGINES)}, "
                             f"got {item!r}")
        out.append((solver, int(steps), eng or "eager"))
    return out


def label(v: Variant) -> str:
    return f"{v[0]}:{v[1]}" + ("" if v[2] == "eager" else f"@{v[2]}")


def _measure(ckpt: str, setting: Setting, episodes: int, solver: str, steps: int, eng: str) -> SettingResult:
    from sentinel import workers

    return workers.measure_setting(ckpt, setting, episodes,
                                   rollout=RolloutConfig(solver=solver, flow_steps=steps, engine=eng))


def sampling_ms(ckpt: str, variants: list[Variant], rows: int, repeats: int = 200) -> list[float]:
    """ms per sampling call of each variant on the checkpoint's expert, interleaved so drift hits all
    alike (a compiled variant is compiled before the timing)."""
    from sentinel.checkpoint import load_deployed
    from sentinel.controller import inference_policy
    from sentinel.engine import kernels_for

    torch.set_num_threads(1)  # as a worker runs (sentinel/workers.py)
    policy = inference_policy(load_deployed(ckpt), "float64")
    ctx = torch.randn(rows, policy.cfg.d_model, dtype=torch.float64)
    x = torch.randn(rows, policy.cfg.chunk, 4, dtype=torch.float64)
    total = [0.0] * len(variants)
    fns = [kernels_for(policy, rows).integrate if eng == "compiled" else policy.integrate for _, _, eng in variants]
    with torch.inference_mode():
        for fn, (solver, steps, _) in zip(fns, variants):
            fn(ctx, x, steps, solver)  # compiles a compiled variant
        for _ in range(repeats):
            for i, (fn, (solver, steps, _)) in enumerate(zip(fns, variants)):
                t0 = time.perf_counter()
                fn(ctx, x, steps, solver)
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
        futs = {(i, s.name): pool.submit(_measure, args.checkpoint, s, args.episodes or s.episodes, *v)
                for i, v in enumerate(variants) for s in sorted(settings, key=lambda s: -s.max_episode_steps)}
        results = [[futs[(i, s.name)].result() for s in settings] for i in range(len(variants))]
    ref = results[0]
    rows = []
    print(f"{len(settings)} settings, paired against {label(variants[0])} on the same held-out seeds")
    for i, ((solver, steps, _), t) in enumerate(zip(variants, ms)):
        name = label(variants[i])
        v = verdict.compare(verdict.pair(ref, results[i]), scope=name)
        rows.append({"variant": name, "evaluations": SOLVER_EVALUATIONS[solver] * steps,
                     "sr": round(v.sr_after, 4), "diff": round(v.diff, 4), "ci_low": round(v.ci_low, 4),
                     "ci_high": round(v.ci_high, 4), "p": round(v.p_value, 4), "gained": v.gained, "lost": v.lost,
                     "discordant": v.gained + v.lost, "pairs": v.n, "sample_ms": round(t, 4),
                     "sample_ratio": round(t / ms[0], 3)})
        print(f"  {name} ({SOLVER_EVALUATIONS[solver] * steps} evaluations): SR {v.sr_after:.3f}, "
              f"{v.diff:+.3f} [{v.ci_low:+.3f}, {v.ci_high:+.3f}], {v.gained} gained / {v.lost} lost of {v.n}, "
              f"McNemar p = {v.p_value:.3g}; sampling {t:.3f} ms a call ({t / ms[0]:.2f}x)")
    out = {"checkpoint": args.checkpoint, "settings": names, "rows": rows,
           "minutes": round((time.time() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
