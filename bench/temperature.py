"""Is a SECL round more than a lower sampling temperature? Models x temperatures, paired.

    python -m bench.temperature [--checkpoint DIR ...] [--temperatures 1.0,0.5,0.3]
                                [--settings a,b,...] [--episodes 60] [--workers 2]

Imitating the policy's own successes concentrates its action distribution, and so does scaling
the flow's initial noise down (`SentinelController.temperature`). This runs every checkpoint at
every temperature on the same held-out seeds (evaluation block, seeds 0..) of the given settings
(default: the six round-0 boundary settings of the default grid from the committed W_base), and
pairs each against the first checkpoint at temperature 1 (exact McNemar, stratified bootstrap).
If W_base at a lower temperature gains what a round gained, and the round's model gains nothing
more from a lower temperature, the round sharpened the policy rather than taught it. Last line:
one JSON object, `rows` with `model`, `temperature`, `sr`, `diff`, `ci_low`, `ci_high`, `p`.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

from envs.settings import Setting, load_grid
from sentinel import verdict
from sentinel.boundary import SettingResult
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig

# the round-0 boundary of the default grid from the committed W_base (docs/results.md, "The learning step")
BOUNDARY0 = ("pick_tight_goal", "pick_wide_spawn_heavy", "push_wide_spawn_disturbed",
             "pull_distractor_qpos_noise", "stack_nominal", "stack_wide_spawn")


def _measure(ckpt: str, setting: Setting, episodes: int, temperature: float) -> SettingResult:
    from sentinel import workers

    return workers.measure_setting(ckpt, setting, episodes, rollout=RolloutConfig(), temperature=temperature)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.temperature", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", help=f"repeatable; default {SMOKE_CHECKPOINT}")
    ap.add_argument("--temperatures", default="1.0,0.5,0.3")
    ap.add_argument("--grid", default="default")
    ap.add_argument("--settings", default=",".join(BOUNDARY0))
    ap.add_argument("--episodes", type=int, default=60, help="held-out episodes per setting")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    ckpts = args.checkpoint or [SMOKE_CHECKPOINT]
    try:
        temps = [float(t) for t in args.temperatures.split(",")]
    except ValueError:
        ap.error(f"--temperatures: comma-separated numbers, got {args.temperatures!r}")
    if any(t <= 0 for t in temps):
        ap.error(f"--temperatures: every temperature must be > 0, got {temps}")
    if args.episodes <= 0:
        ap.error(f"--episodes must be > 0, got {args.episodes}")
    grid = load_grid(args.grid)
    names = [n for n in args.settings.split(",") if n]
    if bad := [n for n in names if n not in {s.name for s in grid.settings}]:
        ap.error(f"--settings: not in grid {args.grid!r}: {bad}")
    settings = [grid[n] for n in names]
    runs = [(c, t) for c in ckpts for t in ([1.0] + [t for t in temps if t != 1.0] if c == ckpts[0] else temps)]
    t0 = time.time()
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futs = {(c, t, s.name): pool.submit(_measure, c, s, args.episodes, t) for c, t in runs for s in settings}
        results = {(c, t): [futs[(c, t, s.name)].result() for s in settings] for c, t in runs}
    ref = results[(ckpts[0], 1.0)]
    rows = []
    print(f"{len(settings)} settings x {args.episodes} held-out episodes, paired against {ckpts[0]} at T = 1")
    for (c, t), res in results.items():
        v = verdict.compare(verdict.pair(ref, res), scope=f"{c}@{t}")
        rows.append({"model": c, "temperature": t, "sr": round(v.sr_after, 4), "diff": round(v.diff, 4),
                     "ci_low": round(v.ci_low, 4), "ci_high": round(v.ci_high, 4), "p": round(v.p_value, 4),
                     "gained": v.gained, "lost": v.lost,
                     "per_setting": {r.setting: round(r.successes / r.episodes, 3) for r in res}})
        print(f"  {c} T={t}: SR {v.sr_after:.3f}, {v.diff:+.3f} [{v.ci_low:+.3f}, {v.ci_high:+.3f}], "
              f"{v.gained} gained / {v.lost} lost, McNemar p = {v.p_value:.3g}")
    out = {"settings": names, "episodes": args.episodes, "rows": rows, "minutes": round((time.time() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
