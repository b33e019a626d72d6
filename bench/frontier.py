"""The alpha frontier: one trained online adapter fused at several alphas, each candidate paired
with the model it was trained on, on held-out seeds.

    python -m bench.frontier --online DIR --boundary s1,s2,... [--checkpoint tests/data/smoke_policy]
                             [--alphas 0.9,0.5,0] [--fusion residual] [--round 1] [--cache DIR] [--workers 2]
                             [--settings s1,s2,...]

`--online` is a round's online adapter (`<SECL_WORK_DIR>/<model>/from-v<k>/<hash>/online`) and
`--checkpoint` the deployed model it was trained on. Fusing is cheap and needs no retraining, so
this measures the gain / forgetting trade-off of `secl.alpha` on exactly one adapter. Every
candidate and the checkpoint run the same held-out seeds (evaluation block): the `--boundary`
settings with `verdict.boundary_episodes` episodes, the other settings with the grid's count,
as in the `ablation` flow, and cached the same way (`--cache`: pass a bench.secl store's
`<SECL_WORK_DIR>/ablation-final` and its W_base episodes are reused). Mastered = the other
settings at or above `gate.mastered` for the checkpoint; `--settings` evaluates only those (the
boundary ones among them). An alpha `a/r` fuses the action expert's adapters at `a` and every
other layer's (encoder, monitor, thought head: `secl.reasoner_alpha`) at `r`, for adapters trained
with `lora.scope` 'all'. Prints a table; last line: JSON with one row per alpha (`boundary_gain`
and its interval, `mastered_drop` (positive = worse) and its interval) and `minutes`.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

ROUNDED = ("boundary_gain", "boundary_ci", "mastered_drop", "mastered_diff_ci")  # to 4 decimals in the output


def four(v):
    """`v` (a number, a list of them, or None) to 4 decimals."""
    if isinstance(v, list):
        return [four(x) for x in v]
    return v if v is None else round(v, 4)


def parse_alpha(text: str) -> tuple[float, float | None]:
    """'a' -> (a, None); 'a/r' -> (a, r): the action expert's alpha and the reasoner layers'."""
    head, _, tail = text.partition("/")
    return float(head), (float(tail) if tail else None)


def main(argv: list[str] | None = None) -> dict:
    from sentinel import overrides as ov
    from sentinel.config import profile_names

    ap = argparse.ArgumentParser(prog="python -m bench.frontier", description=__doc__.split("\n\n")[0])
    ap.add_argument("--online", required=True, help="online adapter directory of one round")
    ap.add_argument("--checkpoint", default="tests/data/smoke_policy", help="the model the adapter was trained on")
    ap.add_argument("--boundary", required=True, help="comma-separated boundary settings of that round")
    ap.add_argument("--alphas", default="0.9,0.5,0", help="comma-separated; 'a/r': action expert at a, the "
                    "reasoner's layers at r")
    ap.add_argument("--settings", default=None, help="evaluate only these settings (default: the whole grid)")
    ap.add_argument("--fusion", choices=["ema", "residual"], default=None, help="default: the profile's")
    ap.add_argument("--round", type=int, default=1, help="the round number the candidates carry")
    ov.add_arguments(ap, profile_names())
    ap.add_argument("--cache", default=None, help="final-evaluation cache (default: a new temporary directory)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)

    from envs.settings import load_grid
    from sentinel import learn, verdict
    from sentinel.config import loop_config
    from sentinel.secl.executor import Pool
    from sentinel.secl.measure import grid_settings, measure_budget

    try:
        alphas = [parse_alpha(a) for a in args.alphas.split(",")]
    except ValueError:
        ap.error(f"--alphas: comma-separated numbers or 'action/reasoner' pairs, got {args.alphas!r}")
    if bad := [x for a in alphas for x in a if x is not None and not 0 <= x <= 1]:
        ap.error(f"--alphas: each in [0, 1], got {bad}")
    if not (Path(args.online) / "adapter_config.json").exists():
        ap.error(f"--online: no adapter_config.json in {args.online!r}")
    try:
        loop = loop_config(args.profile, args.overrides)
    except ValueError as e:
        ap.error(str(e))
    fusion = args.fusion or loop.secl.fusion
    settings = grid_settings(load_grid(loop.grid), loop.eval_episodes)
    names = {s.name for s in settings}
    boundary = args.boundary.split(",")
    if unknown := [b for b in boundary if b not in names]:
        ap.error(f"--boundary: not in grid {loop.grid!r}: {unknown}")
    if args.settings:
        chosen = args.settings.split(",")
        if unknown := [b for b in chosen if b not in names]:
            ap.error(f"--settings: not in grid {loop.grid!r}: {unknown}")
        settings = [s for s in settings if s.name in chosen]
        boundary = [b for b in boundary if b in chosen]
    work = Path(args.cache or tempfile.mkdtemp(prefix="secl-bench-frontier-")).resolve()
    out = work / "frontier" / Path(args.online).resolve().parent.name
    budget = {s.name: max(loop.verdict.boundary_episodes, s.episodes) if s.name in boundary else s.episodes
              for s in settings}
    t0 = time.perf_counter()
    rows = []
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        executor = Pool(pool)
        base = measure_budget(executor, args.checkpoint, settings, budget, loop.rollout, cache=work)
        mastered = [r.setting for r in base if r.sr >= loop.gate.mastered and r.setting not in boundary]
        for alpha, reasoner in alphas:
            model = learn.load_with_online(args.checkpoint, args.online)
            if reasoner is not None and not learn.reasoner_layers(model):
                ap.error(f"--alphas {alpha:g}/{reasoner:g}: {args.online} has no adapter outside the action expert")
            label = f"{alpha:g}" + ("" if reasoner is None else f"-{reasoner:g}")
            ckpt, _ = learn.fuse_into_checkpoint(args.checkpoint, model, alpha, loop.secl.rank_cap,
                                                 out / f"alpha-{label}", args.round, fusion, reasoner)
            after = measure_budget(executor, str(ckpt), settings, budget, loop.rollout, cache=work)
            table = verdict.verdict_table(verdict.pair(base, after), {"boundary": boundary, "mastered": mastered})
            judged = verdict.gain_and_drop(table)
            row = {"alpha": alpha, "reasoner_alpha": reasoner,
                   **{k: four(v) if k in ROUNDED else v for k, v in judged.items()},
                   "per_setting": verdict.setting_diffs(table, boundary)}
            print(json.dumps(row), flush=True)
            rows.append(row)
    print(f"fusion {fusion!r} of {args.online} into {args.checkpoint}; boundary {boundary}; mastered {mastered}")
    print(f"{'alpha':>8s} {'boundary change':>16s} {'95% CI':>18s} {'mastered change':>16s} {'95% CI':>18s}")
    for r in rows:
        mc = r["mastered_diff_ci"] or [float("nan")] * 2
        label = f"{r['alpha']:g}" + ("" if r["reasoner_alpha"] is None else f"/{r['reasoner_alpha']:g}")
        print(f"{label:>8s} {r['boundary_gain']:+16.3f} [{r['boundary_ci'][0]:+.3f}, {r['boundary_ci'][1]:+.3f}] "
              f"{-(r['mastered_drop'] or 0):+16.3f} [{mc[0]:+.3f}, {mc[1]:+.3f}]")
    result = {"frontier": rows, "fusion": fusion, "boundary": boundary, "mastered": mastered,
              "minutes": round((time.perf_counter() - t0) / 60, 1), "work": str(work)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
