"""What a round's adapter training costs: the training of one round's collected dataset under each
variant, side by side in one process.

    python -m bench.train --dataset DIR/boundary_successes.npz [--checkpoint tests/data/smoke_policy]
                          [--variant action_only] [--variant default] [--variant 'default:train.encoder_rows=64']
                          [--steps 100] [--repeats 2]

A variant is an ablation arm (`flows.ablation.ARM_CHANGES`) with optional `:field=value,...`
overrides on the default profile. Each variant trains an online adapter from the checkpoint on the
dataset (a round's `boundary_successes.npz`, e.g. from a `bench.secl` store's `work/<lineage>/from-v*`)
for `--steps` optimiser steps, the variants interleaved `--repeats` times (A B, B A, ...: these machines
drift). From the times at the half and the last step: `setup_s` (loading, the dataset and any cached
contexts), `step_ms` (one optimiser step), and `round_train_s`, the projected training stage of a
round at the variant's `train.steps`; `ratio` is its step_ms over the first variant's. Last line: one
JSON object, `rows` per variant.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from sentinel.config import SMOKE_CHECKPOINT, LoopConfig


def variant_config(text: str) -> LoopConfig:
    """'arm[:field=value,...]': the default profile with the ablation arm's changes, then the overrides."""
    from flows.ablation import ARM_CHANGES
    from sentinel.config import loop_config
    from sentinel.overrides import parse_assignments

    arm, _, rest = text.partition(":")
    if arm not in ARM_CHANGES:
        raise ValueError(f"--variant {text!r}: unknown arm {arm!r} (arms with rounds: {', '.join(ARM_CHANGES)})")
    return loop_config("default", {**ARM_CHANGES[arm], **parse_assignments(filter(None, rest.split(",")))})


def time_training(checkpoint: str, rolls: list, cfg: LoopConfig, steps: int) -> tuple[float, float]:
    """(setup_s, step_ms) of training an online adapter for `steps` steps under `cfg`."""
    from sentinel import learn

    marks: list[float] = []
    t0 = time.perf_counter()
    train = cfg.train.model_copy(update={"steps": steps, "log_every": steps // 2})
    learn.train_online_adapter(checkpoint, rolls, cfg.lora, train, cfg.secl.beta, progress=None,
                               log_fn=lambda metrics, step: marks.append(time.perf_counter()), rows=cfg.collect.rows)
    half, end = marks[0] - t0, marks[-1] - t0
    step_s = (end - half) / (steps - steps // 2)
    return max(half - (steps // 2) * step_s, 0.0), 1000 * step_s


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.train", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", required=True, help="a round's boundary_successes.npz")
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--variant", action="append",
                    help="arm[:field=value,...]; repeatable (default: action_only, default)")
    ap.add_argument("--steps", type=int, default=100, help="optimiser steps timed per variant and repeat")
    ap.add_argument("--repeats", type=int, default=2)
    args = ap.parse_args(argv)
    if args.steps < 4 or args.repeats <= 0:
        ap.error(f"--steps must be >= 4 and --repeats > 0, got {args.steps}, {args.repeats}")
    if not Path(args.dataset).is_file():
        ap.error(f"--dataset: no file {args.dataset!r}")
    texts = args.variant or ["action_only", "default"]
    try:
        configs = [variant_config(t) for t in texts]
    except ValueError as e:
        ap.error(str(e))

    from sentinel import workers

    rolls = workers.load_rollouts(Path(args.dataset))
    times: dict[int, list[tuple[float, float]]] = {i: [] for i in range(len(texts))}
    for rep in range(args.repeats):
        order = range(len(texts)) if rep % 2 == 0 else reversed(range(len(texts)))
        for i in order:
            times[i].append(time_training(args.checkpoint, rolls, configs[i], args.steps))
            print(f"repeat {rep + 1}: {texts[i]}: setup {times[i][-1][0]:.1f} s, {times[i][-1][1]:.1f} ms/step",
                  flush=True)
    rows = []
    for i, text in enumerate(texts):
        setup = sum(t[0] for t in times[i]) / len(times[i])
        step_ms = sum(t[1] for t in times[i]) / len(times[i])
        rows.append({"variant": text, "setup_s": round(setup, 2), "step_ms": round(step_ms, 2),
                     "round_train_s": round(setup + configs[i].train.steps * step_ms / 1000, 1),
                     "train_steps": configs[i].train.steps})
    for r in rows:
        r["ratio"] = round(r["step_ms"] / rows[0]["step_ms"], 3)
        print(f"{r['variant']}: {r['step_ms']:.1f} ms/step ({r['ratio']:.2f}x the first), setup {r['setup_s']:.1f} s, "
              f"a round's training ~{r['round_train_s']:.0f} s at {r['train_steps']} steps")
    out = {"dataset": args.dataset, "trajectories": len(rolls), "steps": args.steps, "repeats": args.repeats,
           "rows": rows}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
