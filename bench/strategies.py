"""One SECL round's learning step, strategy by strategy and alpha by alpha, judged on held-out seeds.

    python -m bench.strategies [--checkpoint tests/data/smoke_policy] [--grid default]
        [--strategies paper,action,action_decisions] [--alphas 0.9,0.5,0] [--episodes 30]
        [--boundary-episodes 60] [--steps N] [--band 0.2,0.8] [--workers 2] [--out DIR]

From one deployed checkpoint, with plain functions (no Prefect, no MLflow), on 2 worker processes
(the round's measure and collect jobs, `sentinel.secl.executor`, longest first on a process pool):

1. boundary selection: the sequential rule on the selection seed block (`selection.seed_offset`),
   so the verdict's seeds are never seen by it;
2. held-out evaluation of the deployed model: boundary settings `--boundary-episodes` episodes,
   the others `--episodes`, from seed 0 (the loop's evaluation block); then the same model again
   on the same seeds in the same (now used) env pools: the A/A check;
3. collection in the boundary settings (the loop's `collect` config, collection seed block);
4. per strategy, one online adapter on that same dataset; per alpha, the fused candidate;
5. every candidate on the same held-out seeds, paired with the deployed model
   (`sentinel.verdict`): per setting, pooled over the boundary settings, pooled over the settings
   the deployed model had mastered (held-out SR >= 0.8).

Strategies: `paper` (adapters on every layer, one row per env step: the loop's default),
`action` (`lora.scope: action`: only the action expert adapts, monitor and thoughts stay the
deployed ones), `action_decisions` (that, with `collect.rows: decisions`), `all_decisions`;
positive controls on EC-Gen episodes instead of the policy's own (`collect.strategy: expert`):
`expert` (every layer) and `expert_action`.
Prints one JSON line per (strategy, alpha) and a last JSON line with the A/A discordance and the
best candidate; `--out` keeps everything (per-episode outcomes, verdict tables) as JSON.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

from envs.settings import load_grid
from sentinel import learn, verdict
from sentinel.checkpoint import save_adapter_dir
from sentinel.config import LoopConfig
from sentinel.secl.executor import Model, Pool, submit_all
from sentinel.secl.measure import measure_budget
from sentinel.secl.select import sequential_rule
from sentinel.sequential import sequential_boundary

STRATEGIES = {
    "paper": {"scope": "all", "rows": "every_step", "data": "own"},
    "action": {"scope": "action", "rows": "every_step", "data": "own"},
    "action_decisions": {"scope": "action", "rows": "decisions", "data": "own"},
    "all_decisions": {"scope": "all", "rows": "decisions", "data": "own"},
    # positive controls (`collect.strategy: expert`): EC-Gen episodes, not the policy's own
    "expert": {"scope": "all", "rows": "every_step", "data": "expert"},
    "expert_action": {"scope": "action", "rows": "every_step", "data": "expert"},
}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.strategies", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="tests/data/smoke_policy")
    ap.add_argument("--grid", default="default")
    ap.add_argument("--strategies", default="paper,action,action_decisions")
    ap.add_argument("--alphas", default="0.9,0.5,0")
    ap.add_argument("--episodes", type=int, default=30, help="held-out episodes per non-boundary setting")
    ap.add_argument("--boundary-episodes", type=int, default=60, help="held-out episodes per boundary setting")
    ap.add_argument("--steps", type=int, default=None, help="adapter steps (default: the loop's train.steps)")
    ap.add_argument("--band", default=None, help="tau_low,tau_high (default: the loop's 0.2,0.8)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", default=None, help="directory for the results JSON and the candidates")
    args = ap.parse_args(argv)
    strategies = args.strategies.split(",")
    unknown = [s for s in strategies if s not in STRATEGIES]
    if unknown:
        ap.error(f"--strategies: unknown {unknown} (known: {', '.join(STRATEGIES)})")
    alphas = [float(a) for a in args.alphas.split(",")]
    if any(not 0 <= a <= 1 for a in alphas):
        ap.error(f"--alphas: each must be in [0, 1], got {alphas}")
    cfg = LoopConfig()
    if args.steps:
        cfg.train.steps = args.steps
    if args.band:
        lo, hi = (float(x) for x in args.band.split(","))
        cfg.secl = cfg.secl.model_copy(update={"tau_low": lo, "tau_high": hi})
    settings = list(load_grid(args.grid).settings)
    out = Path(args.out or ".secl/bench/strategies")
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    record: dict = {"checkpoint": args.checkpoint, "grid": args.grid, "models": {}}

    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        executor = Pool(pool)
        sel = measure_budget(executor, args.checkpoint, settings, {s.name: 30 for s in settings}, cfg.rollout,
                             cfg.selection.seed_offset, sequential_rule(cfg))
        boundary = sequential_boundary(sel, cfg.secl.tau_low, cfg.secl.tau_high, cfg.selection.delta,
                                       cfg.selection.alpha, {s.name: 30 for s in settings})
        print(f"selection ({sum(r.episodes for r in sel)} episodes): boundary {boundary}", flush=True)
        budget = {s.name: args.boundary_episodes if s.name in boundary else args.episodes for s in settings}
        base = measure_budget(executor, args.checkpoint, settings, budget, cfg.rollout)
        again = measure_budget(executor, args.checkpoint, settings, budget, cfg.rollout)
        mastered = [r.setting for r in base if r.sr >= 0.8]
        groups = {"boundary": boundary, "mastered": mastered}
        aa = verdict.compare(verdict.pair(base, again), "A/A")
        print(aa.describe(), flush=True)
        record |= {"boundary": boundary, "mastered": mastered, "selection": [r.model_dump() for r in sel],
                   "aa": aa.as_dict(), "models": {"deployed": [r.model_dump() for r in base],
                                                  "deployed_again": [r.model_dump() for r in again]}}
        datasets: dict[str, list] = {}
        record["collect"] = {}
        for source in dict.fromkeys(STRATEGIES[n]["data"] for n in strategies):
            t_collect = time.perf_counter()
            ccfg = cfg.collect if source == "own" else cfg.collect.model_copy(update={"strategy": "expert"})
            jobs = [dict(model=Model(args.checkpoint), setting=s, cfg=ccfg, rollout=cfg.rollout)
                    for s in settings if s.name in boundary]
            futures = submit_all(executor, "collect", jobs)
            stats = [f.result() for f in futures]
            datasets[source] = [r for st in stats for r in st.rollouts]
            record["collect"][source] = {st.setting: {"kept": st.kept, "successes": st.successes} for st in stats}
            print(f"collect ({source}): {len(datasets[source])} trajectories in "
                  f"{time.perf_counter() - t_collect:.0f} s ({record['collect'][source]})", flush=True)
        lines = []
        for name in strategies:
            spec = STRATEGIES[name]
            episodes = datasets[spec["data"]]
            lora = cfg.lora.model_copy(update={"scope": spec["scope"]})
            t_train = time.perf_counter()
            model, _ = learn.train_online_adapter(args.checkpoint, episodes, lora, cfg.train, cfg.secl.beta,
                                                  progress=None, rows=spec["rows"])
            online_dir = save_adapter_dir(model, "online", out / name / "online")
            train_s = time.perf_counter() - t_train
            for alpha in alphas:
                fused = learn.load_with_online(args.checkpoint, online_dir)
                ckpt, _ = learn.fuse_into_checkpoint(args.checkpoint, fused, alpha, None,
                                                     out / name / f"alpha-{alpha:g}", 1)
                after = measure_budget(executor, str(ckpt), settings, budget, cfg.rollout)
                table = verdict.verdict_table(verdict.pair(base, after), groups)
                line = {"strategy": name, "alpha": alpha, "train_s": round(train_s, 1),
                        **verdict.gain_and_drop(table), "per_setting": verdict.setting_diffs(table, boundary)}
                print(json.dumps(line), flush=True)
                lines.append(line)
                record["models"][f"{name}@{alpha:g}"] = [r.model_dump() for r in after]
                (out / "results.json").write_text(json.dumps(record | {"lines": lines}, indent=1))
    best = max(lines, key=lambda x: (x["boundary_gain"] or -1)) if lines else None
    summary = {"aa_discordance": aa.discordance, "aa_diff": aa.diff, "boundary": boundary,
               "boundary_pairs": sum(budget[s] for s in boundary), "mastered": mastered,
               "best": best and {k: best[k] for k in ("strategy", "alpha", "boundary_gain", "boundary_ci",
                                                     "mastered_drop")},
               "minutes": round((time.perf_counter() - t0) / 60, 1)}
    (out / "results.json").write_text(json.dumps(record | {"lines": lines, "summary": summary}, indent=1))
    print(json.dumps(summary))
    return summary


if __name__ == "__main__":
    main()
