"""Offline pretraining without orchestration: the same functions the `pretrain` flow runs
(expert demos through ManiSkill's RecordEpisode, then `learn.pretrain_base`), writing a
checkpoint directory. Used to regenerate the small committed test checkpoint:

    python -m sentinel.offline --grid smoke --demos 40 --steps 3000 --out tests/data/smoke_policy
"""
from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from envs.demos import load_demos, record_demos
from envs.settings import load_grid
from sentinel.config import PolicyConfig, TrainConfig
from sentinel.learn import pretrain_base


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(prog="python -m sentinel.offline", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="smoke")
    ap.add_argument("--settings", nargs="*", default=None, help="demo settings (default: every setting)")
    ap.add_argument("--demos", type=int, default=40, help="successful expert demos per setting")
    ap.add_argument("--steps", type=int, default=3000)
    ap.add_argument("--batch-size", type=int, default=256)
    ap.add_argument("--seed", type=int, default=50_000, help="first demo env seed")
    ap.add_argument("--out", required=True)
    args = ap.parse_args(argv)
    grid = load_grid(args.grid)
    sources = [s for s in grid.settings if not args.settings or s.name in args.settings]
    episodes = []
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as tmp:
        for s in sources:
            episodes += load_demos(record_demos(s, args.demos, Path(tmp) / s.name, seed=args.seed))
    print(f"{len(episodes)} demos in {time.perf_counter() - t0:.0f} s")
    ckpt, metrics = pretrain_base(episodes, sorted({s.instruction for s in grid.settings}), PolicyConfig(),
                                  TrainConfig(steps=args.steps, batch_size=args.batch_size), args.out)
    print(f"wrote {ckpt} (final loss {metrics.get('loss', float('nan')):.4f})")


if __name__ == "__main__":
    main()
