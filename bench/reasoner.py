"""How much the reasoner holds the policy back: each checkpoint with its own thought memory, and with the
memory's current subtask set from the state at every policy call.

    python -m bench.reasoner [--checkpoint DIR ...] [--settings a,b,...] [--episodes 60] [--block dev]
                             [--workers 2] [--confusion]

Both runs of a checkpoint use the same seeds and the deployed inference; in the second, before every
encoding of a row's memory (the policy call's, and the re-encoding after a thought) the memory's
"now :" field is replaced by `envs.subtasks.subtask_of` of the row's state, the subtask an expert would
be executing there. The monitor, the thoughts, the plan and the reflections stay the policy's own. The
gap is what a reasoner that tracked the state would be worth to this action expert; `agreement` is the
share of the policy's own decision steps whose memory already named the state's subtask; `--confusion`
prints, per setting, where the own memory stood against the state's subtask (the same subtask, k plan
steps behind or ahead, no thought yet) and its most frequent (state, memory) mismatches. Paired per
seed (stratified bootstrap 95% interval, exact McNemar). Refuses the test block. Last line: one JSON
object, `rows` per checkpoint and setting (`sr_own`, `sr_state`, `agreement`) and `pooled` per
checkpoint.
"""
from __future__ import annotations

import argparse
import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import replace
from multiprocessing import get_context

import numpy as np
import pandas as pd

from envs import seeds
from envs.settings import Setting, load_grid
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig
from sentinel.controller import SentinelController

ROUND0_BOUNDARY = ("pick_tight_goal", "pick_distractor", "pick_wide_spawn_heavy", "pull_distractor_qpos_noise",
                   "stack_nominal", "stack_wide_spawn")
"""The round-0 boundary of the study's Table 4 (the committed W_base, docs/results.md)."""


class StateSubtaskController(SentinelController):
    """The deployed controller, with every memory's current subtask set from the state before it is
    encoded (`envs.subtasks.subtask_of`; an empty memory, before the first thought, stays empty)."""

    def __init__(self, *args, family: str, **kwargs):
        self.family = family
        super().__init__(*args, **kwargs)

    def _encode(self, state, rows):
        from envs.subtasks import subtask_of

        for i, r in enumerate(rows.tolist()):
            memory = self.memories[r]
            if not memory.empty:
                now = subtask_of(self.family, state[i].double().numpy()).lower()
                if now != memory.now:
                    self.memories[r] = replace(memory, now=now)
        return super()._encode(state, rows)


def decisions(rolls, family: str, execute: int) -> list[tuple[str, str]]:
    """(the state's subtask, the memory's "now :" subtask, '' before the first thought) at every decision
    step of recorded rollouts, both lower case."""
    from bench.anatomy import now_subtask
    from envs.subtasks import subtask_of

    return [(subtask_of(family, r.obs[t]).lower(), now_subtask(r.step_memory[t]))
            for r in rolls for t in range(0, r.steps, execute)]


def agreement(pairs: list[tuple[str, str]]) -> tuple[int, int]:
    """(decision steps whose memory names the state's subtask, decision steps)."""
    return sum(state == memory for state, memory in pairs), len(pairs)


def confusion(pairs: list[tuple[str, str]], family: str, top: int = 5) -> dict:
    """Where the memory stood against the state's plan position: shares of decision steps `same`,
    `behind_k` / `ahead_k` (k plan steps), `empty` (no thought yet) and `off_plan` (a subtask not in the
    family's plan), and the `top` most frequent (state, memory) mismatches with their counts."""
    from collections import Counter

    from envs.ecgen import TASK_PLANS

    index = {p.lower(): i for i, p in enumerate(TASK_PLANS[family])}
    where: Counter[str] = Counter()
    for state, memory in pairs:
        if not memory:
            where["empty"] += 1
        elif memory not in index:
            where["off_plan"] += 1
        else:
            k = index[memory] - index[state]
            where["same" if k == 0 else f"behind_{-k}" if k < 0 else f"ahead_{k}"] += 1
    n = max(len(pairs), 1)
    mismatches = Counter((s, m) for s, m in pairs if s != m).most_common(top)
    return {"shares": {k: round(v / n, 3) for k, v in sorted(where.items())},
            "mismatches": [{"state": s, "memory": m, "steps": c} for (s, m), c in mismatches]}


def _episodes(ckpt: str, setting: Setting, episodes: int, offset: int, mode: str) -> dict:
    from sentinel import workers
    from sentinel.rollout import run_episodes

    rollout = RolloutConfig()
    policy = workers.deployed_policy(ckpt)
    ctl = (workers.controller(policy, setting, rollout) if mode == "own" else
           workers.controller(policy, setting, rollout, kind=StateSubtaskController, family=setting.family))
    env_seeds = [setting.seed + offset + i for i in range(episodes)]
    with workers.env_batch(setting, rollout, episodes) as envs:
        rolls = run_episodes(envs, ctl, setting, env_seeds, record=mode == "own")
    out = {"seeds": env_seeds, "success": [bool(r.success) for r in rolls]}
    if mode == "own":
        pairs = decisions(rolls, setting.family, policy.cfg.execute)
        out["agreement"], out["confusion"] = agreement(pairs), confusion(pairs, setting.family)
    return out


def paired(pairs: pd.DataFrame) -> dict:
    from sentinel import verdict

    v = verdict.compare(pairs, scope="pooled")
    return {"pairs": v.n, "sr_own": v.sr_before, "sr_state": v.sr_after, "diff": v.diff, "ci_low": v.ci_low,
            "ci_high": v.ci_high, "gained": v.gained, "lost": v.lost, "p": v.p_value}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.reasoner", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", help=f"repeatable; default {SMOKE_CHECKPOINT}")
    ap.add_argument("--grid", default="default")
    ap.add_argument("--settings", default=",".join(ROUND0_BOUNDARY))
    ap.add_argument("--episodes", type=int, default=60, help="episodes per setting and run")
    ap.add_argument("--block", default="dev", choices=("dev", "confirm"), help="seed block (never the test block)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--confusion", action="store_true",
                    help="print where the own memory stood against the state's subtask, per setting")
    args = ap.parse_args(argv)
    if args.episodes <= 0:
        ap.error(f"--episodes must be > 0, got {args.episodes}")
    grid = load_grid(args.grid)
    by_name = {s.name: s for s in grid.settings}
    names = [n for n in args.settings.split(",") if n]
    if bad := [n for n in names if n not in by_name]:
        ap.error(f"--settings: not in grid {args.grid!r}: {bad}")
    from envs.subtasks import LABELLED_FAMILIES
    if bad := [n for n in names if by_name[n].family not in LABELLED_FAMILIES]:
        ap.error(f"--settings: no state labeller for the family of {bad}")
    ckpts = args.checkpoint or [SMOKE_CHECKPOINT]
    offset = seeds.block(args.block).start
    t0 = time.perf_counter()
    jobs = [(c, n, m) for c in ckpts for n in names for m in ("own", "state")]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_episodes, c, by_name[n], args.episodes, offset, m) for c, n, m in jobs]
        done = {job: f.result() for job, f in zip(jobs, futures)}
    rows, pooled = [], {}
    for c in ckpts:
        frames = []
        for n in names:
            own, state = done[(c, n, "own")], done[(c, n, "state")]
            frame = pd.DataFrame({"setting": n, "seed": own["seeds"], "before": np.int64(own["success"]),
                                  "after": np.int64(state["success"])})
            frames.append(frame)
            hit, steps = own["agreement"]
            rows.append({"model": c, "setting": n, "episodes": args.episodes, "sr_own": float(frame["before"].mean()),
                         "sr_state": float(frame["after"].mean()), "agreement": round(hit / steps, 3),
                         "decision_steps": steps, "confusion": own["confusion"]})
            print(f"{c} {n}: SR {rows[-1]['sr_own']:.3f} own memory, {rows[-1]['sr_state']:.3f} with the state's "
                  f"subtask; the own memory named the state's subtask at {rows[-1]['agreement']:.1%} of {steps} "
                  f"decision steps")
            if args.confusion:
                shares = ", ".join(f"{k} {v:.0%}" for k, v in own["confusion"]["shares"].items())
                print(f"  memory against the state's subtask: {shares}")
                for m in own["confusion"]["mismatches"]:
                    print(f"    state {m['state']!r}, memory {m['memory'] or '(none)'!r}: {m['steps']} steps")
        pooled[c] = paired(pd.concat(frames, ignore_index=True))
        p = pooled[c]
        print(f"{c} pooled: {p['sr_own']:.3f} -> {p['sr_state']:.3f}, {p['diff']:+.3f} [{p['ci_low']:+.3f}, "
              f"{p['ci_high']:+.3f}], {p['gained']} gained / {p['lost']} lost of {p['pairs']} pairs")
    out = {"block": args.block, "episodes": args.episodes, "rows": rows, "pooled": pooled,
           "minutes": round((time.perf_counter() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
