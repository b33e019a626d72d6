"""Where a model's failed episodes end: holding the cube under a stale subtask or a stale error, released
off target, never grasped. Paired on the same seeds for every checkpoint.

    python -m bench.anatomy [--checkpoint DIR ...] [--settings stack_nominal,stack_wide_spawn]
                            [--episodes 30] [--block dev] [--flow-steps N] [--new-subtask-bias 1,2] [--workers 2]

Each episode runs as the measure runs it (the deployed inference, the block's seeds 0..), recorded,
and is classified by its last step (`episode_end`): the status and the "now :" subtask of the
thought memory the last action was conditioned on, whether the gripper still held the primary
object, and, where it let go, how far that object was from its target then. A failure that ends holding the object with
its target within tolerance in xy is the policy stopping one subtask short (W_base's stacking: cube
A hovering above cube B, 'now : move above cube b' in memory). Last line: one JSON object, `rows`
with `model`, `setting`, `episodes`, `successes`, `kinds` (count per kind) and `stuck_on` (count per
final subtask of the failures that end holding the object), `state_on` (the subtask the state
labeller, `envs.subtasks`, reads from those failures' last state) and `memory_is_state` (how many of
them had the memory naming the state's subtask: a reasoner that was right and an action expert that
did not finish the subtask, where the rest are a memory that did not move on). With several checkpoints, `paired` holds
each later one against the first on those identical starts (`sentinel.verdict`: the change, its
stratified bootstrap 95% interval and McNemar's p, per setting and pooled): e.g. a round's candidate
against its deployed model on the `confirm` block, which no decision reads. `--new-subtask-bias B,...`
also runs each checkpoint with B added to its status monitor's New-subtask logit (`<checkpoint>@new_subtask+B`):
what a monitor that marked more subtask ends would be worth to the same model.
"""
from __future__ import annotations

import argparse
import json
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import numpy as np

from envs import seeds
from envs.observation import LAYOUT
from envs.settings import Setting, load_grid
from envs.thoughts import ERROR, NEW_SUBTASK
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig
from sentinel.controller import SentinelController

KINDS = ("success", "holding_stale_subtask", "holding_stale_error", "released_at_target", "released_off_target",
         "never_grasped", "not_at_goal")
"""How an episode ends (`episode_end`). 'released_at_target': let go with the object at its target (within
the goal tolerance in xy, `AT_TARGET_Z` in height), which then moved off it; 'not_at_goal': a failure of a
family that does not grasp (push, pull)."""
AT_TARGET_Z = 0.01
"""Height slack (m) of 'released_at_target'."""


def now_subtask(memory: str) -> str:
    """The 'now :' field of a rendered thought memory ('' if none)."""
    if "now : " not in memory:
        return ""
    return memory.split("now : ", 1)[1].split(" reflect : ", 1)[0].split(" plan : ", 1)[0].strip()


def episode_end(r, grasps: bool) -> tuple[str, str]:
    """(kind, final subtask) of a recorded rollout (`obs`, `status`, `step_memory`); `grasps`: the
    family picks its object up (pick, stack)."""
    if r.success:
        return "success", ""
    obs = np.asarray(r.obs)
    last = r.steps - 1
    subtask = now_subtask(r.step_memory[last]) if r.step_memory else ""
    if not grasps:
        return "not_at_goal", subtask
    held = obs[:, LAYOUT["is_grasped"]][:, 0] > 0.5
    if held[r.steps]:
        return ("holding_stale_error" if int(r.status[last]) == ERROR else "holding_stale_subtask"), subtask
    if not held.any():
        return "never_grasped", subtask
    t = int(np.flatnonzero(held)[-1]) + 1                            # the first observation after letting go
    off = obs[t, LAYOUT["target_minus_object"]]
    at = np.linalg.norm(off[:2]) <= obs[t, LAYOUT["goal_tolerance"]][0] and abs(off[2]) <= AT_TARGET_Z
    return ("released_at_target" if at else "released_off_target"), subtask


def state_subtask(r, family: str) -> str:
    """The subtask the state labeller reads from the state the rollout's last action was chosen in ('' for a
    family without one), lower case as a memory spells it."""
    from envs.subtasks import LABELLED_FAMILIES, subtask_of

    if family not in LABELLED_FAMILIES:
        return ""
    return subtask_of(family, np.asarray(r.obs)[r.steps - 1]).lower()


class NewSubtaskBiasController(SentinelController):
    """The deployed controller with its monitor's New-subtask logit raised by `bias` (`--new-subtask-bias`)."""

    def __init__(self, *args, bias: float, **kwargs):
        self.bias = bias
        super().__init__(*args, **kwargs)

    def status_logits(self, context):
        out = super().status_logits(context).clone()
        out[:, NEW_SUBTASK] += self.bias
        return out


def _episodes(ckpt: str, setting: Setting, episodes: int, offset: int,
              rollout: RolloutConfig, bias: float = 0.0) -> list[tuple[bool, str, str, str]]:
    from sentinel import workers
    from sentinel.rollout import run_episodes

    policy = workers.deployed_policy(ckpt)
    grasps = setting.family in ("pick_cube", "stack_cube")
    ctl = workers.controller(policy, setting, rollout, kind=NewSubtaskBiasController, bias=bias) if bias else \
        workers.controller(policy, setting, rollout)
    with workers.env_batch(setting, rollout, episodes) as envs:
        rolls = run_episodes(envs, ctl, setting, [setting.seed + offset + i for i in range(episodes)], record=True)
    return [(r.success, *episode_end(r, grasps), state_subtask(r, setting.family)) for r in rolls]


def paired(jobs: list[tuple[str, Setting]], ends: list[list[tuple]], offset: int) -> list[dict]:
    """Each checkpoint after the first against the first, on the same seeds: per-setting verdicts, then
    the pooled one (`sentinel.verdict`)."""
    import pandas as pd

    from sentinel import verdict

    frames: dict[str, list[pd.DataFrame]] = {}
    for (c, s), end in zip(jobs, ends):
        frames.setdefault(c, []).append(pd.DataFrame({
            "setting": s.name, "seed": [s.seed + offset + i for i in range(len(end))],
            "success": np.int64([e[0] for e in end])}))
    first, *rest = (pd.concat(f, ignore_index=True) for f in frames.values())
    out = []
    for c, after in zip(list(frames)[1:], rest):
        pairs = first.rename(columns={"success": "before"}).assign(after=after["success"])
        verdicts = [*verdict.per_setting(pairs), verdict.compare(pairs)]
        out.append({"before": jobs[0][0], "after": c, "verdicts": verdicts})
    return out


def summary(model: str, setting: str, ends: list[tuple[bool, str, str, str]]) -> dict:
    """Counts of `ends` ((success, kind, memory's subtask, state's subtask) per episode)."""
    kinds = Counter(k for _, k, _, _ in ends)
    held = [(m, st) for _, k, m, st in ends if k.startswith("holding")]
    return {"model": model, "setting": setting, "episodes": len(ends), "successes": sum(e[0] for e in ends),
            "kinds": {k: kinds.get(k, 0) for k in KINDS}, "stuck_on": dict(Counter(m for m, _ in held).most_common()),
            "state_on": dict(Counter(st for _, st in held if st).most_common()),
            "memory_is_state": sum(bool(st) and m == st for m, st in held)}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.anatomy", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", action="append", help=f"repeatable; default {SMOKE_CHECKPOINT}")
    ap.add_argument("--grid", default="default")
    ap.add_argument("--settings", default="stack_nominal,stack_wide_spawn")
    ap.add_argument("--episodes", type=int, default=30, help="episodes per setting")
    ap.add_argument("--block", default="dev", choices=("dev", "confirm"), help="seed block (never the test block)")
    ap.add_argument("--flow-steps", type=int, default=None,
                    help="Euler steps of the action expert (default: rollout.flow_steps, what the loop deploys)")
    ap.add_argument("--new-subtask-bias", default="",
                    help="comma-separated logit offsets: each checkpoint also runs with its monitor's New-subtask "
                         "logit raised by each")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    if args.episodes <= 0:
        ap.error(f"--episodes must be > 0, got {args.episodes}")
    try:
        biases = [float(b) for b in args.new_subtask_bias.split(",") if b]
    except ValueError:
        ap.error(f"--new-subtask-bias: not a list of numbers: {args.new_subtask_bias!r}")
    if any(b == 0 for b in biases):
        ap.error(f"--new-subtask-bias: 0 is the checkpoint itself, got {args.new_subtask_bias!r}")
    if args.flow_steps is not None and args.flow_steps <= 0:
        ap.error(f"--flow-steps must be > 0, got {args.flow_steps}")
    rollout = RolloutConfig() if args.flow_steps is None else RolloutConfig(flow_steps=args.flow_steps)
    grid = load_grid(args.grid)
    by_name = {s.name: s for s in grid.settings}
    names = [n for n in args.settings.split(",") if n]
    if bad := [n for n in names if n not in by_name]:
        ap.error(f"--settings: not in grid {args.grid!r}: {bad}")
    ckpts = args.checkpoint or [SMOKE_CHECKPOINT]
    offset = seeds.block(args.block).start
    t0 = time.perf_counter()
    runs = [(c, c, 0.0) for c in ckpts] + [(f"{c}@new_subtask+{b:g}", c, b) for c in ckpts for b in biases]
    jobs = [(label, by_name[n]) for label, _, _ in runs for n in names]
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        futures = [pool.submit(_episodes, c, by_name[n], args.episodes, offset, rollout, b)
                   for _, c, b in runs for n in names]
        ends = [f.result() for f in futures]
    rows = [summary(c, s.name, end) for (c, s), end in zip(jobs, ends)]
    for row in rows:
        kinds = ", ".join(f"{k} {v}" for k, v in row["kinds"].items() if v)
        print(f"{row['model']} {row['setting']}: {kinds}; holding, stuck on: {row['stuck_on']}; the state's "
              f"subtask there: {row['state_on']} ({row['memory_is_state']} with the memory naming it)")
    comparisons = paired(jobs, ends, offset)
    for comp in comparisons:
        print(f"{comp['after']} against {comp['before']}, paired on the same {args.block} starts:")
        print("\n".join(f"  {v.describe()}" for v in comp["verdicts"]))
    out = {"block": args.block, "episodes": args.episodes, "flow_steps": rollout.flow_steps, "rows": rows,
           "paired": [c | {"verdicts": [v.as_dict() for v in c["verdicts"]]} for c in comparisons],
           "minutes": round((time.perf_counter() - t0) / 60, 1)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
