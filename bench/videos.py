"""What rollout videos cost a round: the `video` stage on the default grid's boundary settings.

    python -m bench.videos [--checkpoint tests/data/smoke_policy] [--settings a,b,...] [--workers 2]
                           [--round-seconds S]

Records, as the flow does, the first held-out episode of each setting with two models (here the
same checkpoint twice, which costs the same as deployed + candidate) in one rendering env per
setting, settings spread over `--workers` processes. Prints per-setting seconds and, last, one
JSON object: `seconds` (wall), `videos`, `mb` (MP4 bytes), and `round_fraction` when
`--round-seconds` (a measured round's wall time) is given.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

# the round-1 boundary of the default grid from the committed W_base (docs/results.md)
BOUNDARY = ("pick_tight_goal,pick_wide_spawn_heavy,push_wide_spawn_disturbed,pull_distractor_qpos_noise,"
            "stack_nominal,stack_wide_spawn")


def _one(checkpoint: str, name: str) -> tuple[str, float, int, list[bool]]:
    from envs.settings import load_grid
    from sentinel import video

    setting = {s.name: s for s in load_grid("default").settings}[name]
    t0 = time.perf_counter()
    vids = video.record([checkpoint, checkpoint], setting, setting.seed)
    return name, time.perf_counter() - t0, sum(len(v.mp4) for v in vids), [v.success for v in vids]


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.videos", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default="tests/data/smoke_policy")
    ap.add_argument("--settings", default=BOUNDARY)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--round-seconds", type=float, default=None)
    args = ap.parse_args(argv)
    names = args.settings.split(",")
    t0 = time.perf_counter()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        rows = list(pool.map(_one, [args.checkpoint] * len(names), names))
    wall = time.perf_counter() - t0
    for name, secs, size, ok in rows:
        print(f"{name:28s} {secs:6.1f} s  {size / 1e3:7.1f} kB  outcomes {ok}")
    out = {"seconds": round(wall, 1), "videos": 2 * len(rows), "settings": len(rows), "workers": args.workers,
           "mb": round(sum(r[2] for r in rows) / 1e6, 2)}
    if args.round_seconds:
        out["round_fraction"] = round(wall / args.round_seconds, 3)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
