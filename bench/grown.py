"""A round on the grid a lineage grew against a round on the round-0 grid, side by side: does a
round's cost grow with the grid?

    python -m bench.grown --work DIR [--lineage bench-default] [--experiment bench-secl]
                          [--profile frontier] [--set KEY=VALUE ...] [--order ab|abba]

`--work` is a `bench.secl` store (its `mlflow.db`) holding a lineage that ran some rounds.
- Round A is the lineage's first round as it would run today: W_base (the lineage's round-0
  version) on the profile's grid, round 1, with the round-0 row as its history.
- Round B is the lineage's next round: its last model on the grid it grew (the frontier's
  admitted settings, `envs.frontier.replay` of its family tree), round K + 1, with the lineage's
  matrix as its history and its boundaries (so the schedule rotates and parks as the loop would).
Both are bare rounds (`sentinel.secl.round.run_round` on a fresh local Dask cluster each, the
no-op logger, as `bench.round`'s), cold (every stage runs, the deployed model's measure
included), with the profile's frontier stage, and without the held-out settings' baseline
(which only a lineage's first round pays). `--order abba` runs A, B, B, A and reports each
round's mean, so a drift of the host's speed cancels. `ratio` = B / A is the issue's "a round
costs at most 1.5x the round-0 grid's round". Last line: JSON with `round_a_s`, `round_b_s`,
`ratio`, per round the settings in its grid and measured, its boundary, its stages and the
hypervisor's steal (`bench.round`), and `minutes`.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from bench import store

STAGES = ["measure", "select_boundary", "frontier", "collect", "train_adapter", "fuse", "evaluate", "videos",
          "verdict"]


def lineage_inputs(client, experiment: str, lineage: str, loop) -> dict:
    """What rounds A and B start from, read from the store: W_base's and the last model's
    checkpoints, the grid and the grown grid, the matrix and the boundaries per round."""
    from envs.frontier import replay
    from envs.settings import load_grid
    from sentinel import tracking
    from sentinel.secl.measure import grid_settings

    _, lin, versions = store.read_lineage(client, experiment, lineage)
    last = max(versions, default=0)
    if 0 not in versions or last == 0 or lin.matrix.empty:
        raise ValueError(f"--lineage: '{lineage}' needs a round-0 version and at least one promoted round")
    grid = grid_settings(load_grid(loop.grid), loop.eval_episodes)
    return {"w_base": str(tracking.download_checkpoint(client, versions[0])),
            "last_model": str(tracking.download_checkpoint(client, versions[last])), "last_round": last,
            "grid": grid, "grown": replay(grid, lin.tree),
            "history": lin.matrix.loc[lin.matrix.index <= last],
            "boundaries": {k: v for k, v in lin.history.items() if k <= last}}


def one_round(loop, checkpoint: str, settings, round_: int, history, boundaries, work: Path) -> dict:
    """One bare, cold round on a fresh local cluster (workers warmed: imports and the policy, no
    env pools), timed by stage."""
    from distributed import Client

    from bench.round import cpu_times, local_cluster, steal_fraction, warm
    from sentinel.checkpoint import checkpoint_digest
    from sentinel.secl.executor import DaskClient, Model
    from sentinel.secl.log import NullLog
    from sentinel.secl.round import run_round

    with local_cluster(loop.runner.n_workers) as c, Client(c) as dask:
        warm(dask, checkpoint)
        cpu0, t0 = cpu_times(), time.perf_counter()
        done = run_round(loop, settings, Model(checkpoint, checkpoint_digest(checkpoint)), round_, work,
                         DaskClient(dask), NullLog(), history=history, boundaries=boundaries, held_out_base=False)
        wall = time.perf_counter() - t0
        steal = steal_fraction(cpu0, cpu_times())
    plan = done.plan.as_dict() if done.plan else {}
    return {"round_s": round(wall, 2), "grid": len(done.settings), "measured": len(plan.get("measured", settings)),
            "boundary": len(done.boundary), "status": done.status,
            "stages_s": {k: round(v, 2) for k, v in done.seconds.items()}, "steal": steal}


def main(argv: list[str] | None = None) -> dict:
    from sentinel import overrides as ov
    from sentinel.config import loop_config, profile_names

    ap = argparse.ArgumentParser(prog="python -m bench.grown", description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="a bench.secl store (the directory holding mlflow.db)")
    ap.add_argument("--lineage", default="bench-default")
    ap.add_argument("--experiment", default="bench-secl")
    ov.add_arguments(ap, profile_names(), default="frontier")
    ap.add_argument("--order", choices=["ab", "abba"], default="ab")
    args = ap.parse_args(argv)
    work = Path(args.work).resolve()
    try:
        loop = loop_config(args.profile, {**ov.as_mapping(args.overrides), "evaluate_online": False})
        client = store.open_store(work)
        got = lineage_inputs(client, args.experiment, args.lineage, loop)
    except ValueError as e:
        ap.error(str(e))
    tmp = Path(tempfile.mkdtemp(prefix="secl-bench-grown-"))
    os.environ["SECL_WORK_DIR"] = str(tmp / "work")
    t0 = time.perf_counter()
    rounds = {"a": (got["w_base"], got["grid"], 1, got["history"].loc[[0], [s.name for s in got["grid"]]], {}),
              "b": (got["last_model"], got["grown"], got["last_round"] + 1, got["history"], got["boundaries"])}
    runs: dict[str, list[dict]] = {"a": [], "b": []}
    for i, key in enumerate(args.order):
        ckpt, settings, rnd, history, boundaries = rounds[key]
        print(f"round {key.upper()} ({i + 1} of {len(args.order)}): round {rnd}, {len(settings)} settings in its grid",
              flush=True)
        runs[key].append(one_round(loop, ckpt, settings, rnd, history, boundaries, tmp / f"{key}{i}"))
        print(f"  {runs[key][-1]['round_s']:.1f} s, measured {runs[key][-1]['measured']}, "
              f"boundary {runs[key][-1]['boundary']}, {runs[key][-1]['status']}", flush=True)
    mean = {k: sum(r["round_s"] for r in v) / len(v) for k, v in runs.items()}
    print(f"{'stage':16s} " + " ".join(f"{k.upper() + str(i):>8s}" for k in "ab" for i in range(len(runs[k]))))
    for st in STAGES:
        print(f"{st:16s} " + " ".join(f"{r['stages_s'].get(st, 0.0):8.1f}" for k in "ab" for r in runs[k]))
    out = {"round_a_s": round(mean["a"], 2), "round_b_s": round(mean["b"], 2),
           "ratio": round(mean["b"] / mean["a"], 3), "order": args.order, "lineage": args.lineage,
           "last_round": got["last_round"], "profile": args.profile, "runs": runs,
           "minutes": round((time.perf_counter() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
