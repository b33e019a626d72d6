"""Can one setting be learnt from its own kept successes? An adapter on that setting's rollouts alone.

    python -m bench.learnable --setting stack_nominal --work .secl/bench-secl [--lineages 'bench-default*']
                              [--checkpoint DIR] [--scope action] [--r 8] [--steps 1500] [--alphas 0,0.5]
                              [--episodes 60]

A round trains one adapter on every boundary setting's rollouts together, at `lora.scope` and the
round's `train.*`. This takes the rollouts of one setting from the fresh collections of every round
of the given lineages in a `bench.secl` store (`--work`; `collected_datasets`), trains one online
adapter on them alone from the checkpoint (W_base by default), fuses it at each alpha (residual
rule) and pairs each fused model with the checkpoint on the same dev seeds of that setting. If an
adapter trained on ten rounds' worth of one setting's successes does not lift it, the setting's
rounds are not short of data; a scope or a capacity that does lift it says what they lack. Last
line: one JSON object, `rows` with `alpha`, `sr`, `diff` and its paired bootstrap interval,
`gained`, `lost`, `p` (exact McNemar), beside `base_sr`, `trajectories`, `train_s`.
"""
from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

from envs.settings import load_grid
from sentinel import verdict
from sentinel.config import SMOKE_CHECKPOINT, AdapterTrainConfig, LoopConfig, LoraConfig, RolloutConfig


def collected_datasets(work: Path, lineages: str) -> list[Path]:
    """The fresh collection of every round of the lineages matching `lineages` (a glob) in a
    `bench.secl` store: `run_round` writes it as `boundary_successes.npz` in its round's work
    directory, the store's `work` folder, then `<lineage>/from-v<deployed version>/`."""
    return sorted((work / "work").glob(f"{lineages}/from-v*/boundary_successes.npz"))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.learnable", description=__doc__.split("\n\n")[0])
    ap.add_argument("--setting", required=True)
    ap.add_argument("--work", required=True, help="a bench.secl store (its --work)")
    ap.add_argument("--lineages", default="bench-default*", help="glob of the lineages whose collections to read")
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--grid", default="default")
    ap.add_argument("--scope", default="action", choices=("action", "all"))
    ap.add_argument("--r", type=int, default=8, help="LoRA rank")
    ap.add_argument("--steps", type=int, default=AdapterTrainConfig().steps)
    ap.add_argument("--alphas", default="0,0.5")
    ap.add_argument("--episodes", type=int, default=60, help="dev episodes of the setting per model")
    args = ap.parse_args(argv)
    setting = {s.name: s for s in load_grid(args.grid).settings}.get(args.setting)
    if setting is None:
        ap.error(f"--setting: not in grid {args.grid!r}: {args.setting!r}")
    files = collected_datasets(Path(args.work), args.lineages)
    if not files:
        ap.error(f"--work/--lineages: no round collection of a lineage matching {args.lineages!r} in {args.work!r}")
    try:
        alphas = [float(a) for a in args.alphas.split(",")]
    except ValueError:
        ap.error(f"--alphas: comma-separated numbers, got {args.alphas!r}")
    if any(not 0 <= a <= 1 for a in alphas):
        ap.error(f"--alphas: each in [0, 1], got {alphas}")
    if args.r <= 0 or args.steps <= 0 or args.episodes <= 0:
        ap.error(f"--r, --steps and --episodes must be > 0, got {args.r}, {args.steps}, {args.episodes}")

    from sentinel import learn, workers
    from sentinel.checkpoint import save_adapter_dir

    loop = LoopConfig()
    rolls = [r for f in files for r in workers.load_rollouts(f) if r.setting == args.setting]
    if not rolls:
        ap.error(f"--lineages: no rollout of {args.setting!r} in the {len(files)} collection(s)")
    rollout = RolloutConfig()
    base = workers.measure_setting(args.checkpoint, setting, args.episodes, rollout=rollout)
    t0 = time.perf_counter()
    model, _ = learn.train_online_adapter(args.checkpoint, rolls, LoraConfig(scope=args.scope, r=args.r),
                                          loop.train.model_copy(update={"steps": args.steps}), loop.secl.beta,
                                          progress=None, rows=loop.collect.rows)
    train_s = time.perf_counter() - t0
    out = Path(tempfile.mkdtemp(prefix="learnable-"))
    online = save_adapter_dir(model, "online", out / "online")
    rows = []
    for a in alphas:
        ckpt, _ = learn.fuse_into_checkpoint(args.checkpoint, learn.load_with_online(args.checkpoint, online), a, None,
                                             out / f"alpha_{a}", 1, rule=loop.secl.fusion)
        res = workers.measure_setting(ckpt, setting, args.episodes, rollout=rollout)
        row = verdict.compare(verdict.pair([base], [res]), scope=args.setting)
        rows.append({"alpha": a, "sr": res.sr, "diff": row.diff, "ci_low": row.ci_low, "ci_high": row.ci_high,
                     "gained": row.gained, "lost": row.lost, "p": row.p_value})
        print(f"alpha {a}: {args.setting} {base.sr:.3f} -> {res.sr:.3f} ({row.gained} gained / {row.lost} lost, "
              f"p = {row.p_value:.3f})")
    result = {"setting": args.setting, "scope": args.scope, "r": args.r, "steps": args.steps, "files": len(files),
              "trajectories": len(rolls), "base_sr": base.sr, "episodes": args.episodes,
              "train_s": round(train_s, 1), "rows": rows}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
