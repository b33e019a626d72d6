"""Offline pretraining without orchestration: the same functions the `pretrain` flow runs
(EC-Gen data, then `learn.pretrain_base`), writing a checkpoint directory. Used to regenerate
the small committed test checkpoint and to train the ablation's variants:

    python -m sentinel.offline --data-grid ecgen --episodes 40 --steps 3000 --out tests/data/smoke_policy
    python -m sentinel.offline --data DIR --monitor token --out DIR2     # w/o SM, same data
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from envs.ecgen import ECGenConfig
from envs.ecgen_data import generate, load_ecgen
from envs.settings import load_grid
from sentinel.config import PolicyConfig, TrainConfig
from sentinel.learn import pretrain_base


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m sentinel.offline", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-grid", default="ecgen", help="EC-Gen source settings")
    ap.add_argument("--settings", nargs="*", default=None, help="data settings (default: every setting)")
    ap.add_argument("--episodes", type=int, default=40, help="EC-Gen attempts per setting")
    ap.add_argument("--data", default=None, help="EC-Gen directory (reused if complete; default: <out>/../ecgen)")
    ap.add_argument("--eval-grid", default="default", help="grid whose instructions the tokenizer must know")
    ap.add_argument("--monitor", choices=["expert", "token"], default="expert")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0, help="EC-Gen seed and training seed (a second W_base: another seed)")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    sources = [s for s in load_grid(args.data_grid).settings if not args.settings or s.name in args.settings]
    data = Path(args.data) if args.data else Path(args.out).parent / f"{Path(args.out).name}-ecgen"
    t0 = time.perf_counter()
    generate(sources, args.episodes, ECGenConfig(seed=args.seed), data, workers=args.workers)
    episodes = load_ecgen(data)
    print(f"{len(episodes)} EC-Gen episodes in {time.perf_counter() - t0:.0f} s")
    instructions = sorted({s.instruction for s in load_grid(args.eval_grid).settings}
                          | {s.instruction for s in sources})
    ckpt, metrics = pretrain_base(episodes, instructions, PolicyConfig(monitor=args.monitor),
                                  TrainConfig(steps=args.steps, batch_size=args.batch_size, seed=args.seed), args.out)
    print(f"wrote {ckpt} (final loss {metrics.get('loss', float('nan')):.4f})")


if __name__ == "__main__":
    main()
