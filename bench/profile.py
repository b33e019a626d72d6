"""Where the measure stage's rollout time goes, by component (docs/benchmarks.md).

    python -m bench.profile [--grid default] [--checkpoint DIR] [--episodes 8] [--envs 8] [--settings ...]

Runs `workers.measure_setting` (the Sentinel policy, `on_demand`, K envs side by side) on each
setting in this process, with a timer around each component. Times are exclusive: a component's
own time, without the tracked components it calls. `python, other` is the wall time no timer
claims (the rollout loop, ManiSkill's own Python around its calls, wrappers, tensor glue).
Prefect, Dask and MLflow are not in this process: `python -m bench.round` gives their share
(`orchestration_fraction`). Last line: JSON with each component's seconds and share.
"""
from __future__ import annotations

import argparse
import json
import time
from collections import defaultdict

import torch

from envs.settings import load_grid
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig


class Timers:
    """Exclusive wall time per label, for nested wrapped calls."""

    def __init__(self):
        self.own: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._stack: list[list] = []

    def wrap(self, owner, name: str, label: str, opaque: bool = False) -> None:
        """Time `owner.name` under `label`; inside an `opaque` one, nothing else is timed (its
        own calls, e.g. the reset that builds a new env's scene, count as its time)."""
        fn = getattr(owner, name)
        timers = self

        def timed(*a, **k):
            if timers._stack and timers._stack[-1][2]:
                return fn(*a, **k)
            frame = [label, 0.0, opaque]  # label, time of tracked children, opaque
            timers._stack.append(frame)
            t0 = time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                dt = time.perf_counter() - t0
                timers._stack.pop()
                timers.own[label] += dt - frame[1]
                timers.calls[label] += 1
                if timers._stack:
                    timers._stack[-1][1] += dt

        setattr(owner, name, timed)


COMPONENTS = {
    "env construction (make_env: scene, robot; once per env of a worker's pool)": [("sentinel.workers", "make_env")],
    "simulator: controller + IK (set_action)": [("mani_skill.agents.base_agent:BaseAgent", "set_action")],
    "simulator: physics (scene.step)": [("mani_skill.envs.scene:ManiSkillScene", "_gpu_apply_all"),
                                        ("mani_skill.envs.scene:ManiSkillScene", "step")],
    "simulator: task evaluate (success, grasp)": [("mani_skill.envs.sapien_env:BaseEnv", "get_info")],
    "simulator: episode reset": [("mani_skill.envs.sapien_env:BaseEnv", "reset")],
    "state observation (envs/observation.py)": [("envs.wrappers", "observe")],
    "policy: encoder (prefix + state tokens)": [("sentinel.controller:SentinelController", "_encode")],
    "policy: status monitor": [("sentinel.policy:SentinelPolicy", "status_logits")],
    "policy: thought tokens": [("sentinel.policy:SentinelPolicy", "generate_thought")],
    "policy: action sampling (flow, 10 Euler steps)": [("sentinel.policy:SentinelPolicy", "integrate")],
    "policy: controller bookkeeping": [("sentinel.controller:SentinelController", "act")],
}


def _resolve(path: str):
    import importlib

    mod, _, cls = path.partition(":")
    obj = importlib.import_module(mod)
    return getattr(obj, cls) if cls else obj


def install(timers: Timers) -> None:
    for label, targets in COMPONENTS.items():
        for owner, name in targets:
            obj = _resolve(owner)
            if hasattr(obj, name):
                timers.wrap(obj, name, label, opaque=label.startswith("env construction"))


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="default")
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--episodes", type=int, default=30, help="episodes per setting (the default grid's budget)")
    ap.add_argument("--envs", type=int, default=RolloutConfig().envs_per_worker, help="K envs side by side")
    ap.add_argument("--settings", nargs="*", default=None, help="default: every setting of the grid")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from sentinel import workers

    timers = Timers()
    install(timers)
    grid = load_grid(args.grid)
    settings = [grid[n] for n in args.settings] if args.settings else list(grid.settings)
    rollout = RolloutConfig(envs_per_worker=args.envs)
    workers.deployed_policy(args.checkpoint)
    t0 = time.perf_counter()
    steps = episodes = 0
    for s in settings:
        r = workers.measure_setting(args.checkpoint, s, args.episodes, rollout=rollout)
        steps += round(r.mean_steps * r.episodes)
        episodes += r.episodes
        print(f"  {s.name:28s} SR {r.sr:.2f}  {r.mean_steps:5.1f} steps/episode  {r.seconds:6.1f} s", flush=True)
    wall = time.perf_counter() - t0
    rows = dict(sorted(timers.own.items(), key=lambda kv: -kv[1]))
    rows["python, other (rollout loop, wrappers, glue)"] = wall - sum(rows.values())
    print(f"\n{episodes} episodes, {steps} env steps, {wall:.1f} s ({steps / wall:.1f} steps/s), K = {args.envs}, "
          f"one process, one thread\n")
    print("| component | seconds | share | per env step |")
    print("|---|---|---|---|")
    for label, sec in rows.items():
        print(f"| {label} | {sec:.1f} | {sec / wall:.0%} | {1000 * sec / max(steps, 1):.2f} ms |")
    out = {"wall_s": round(wall, 2), "episodes": episodes, "steps": steps, "envs": args.envs,
           "steps_per_s": round(steps / wall, 1),
           "components_s": {k: round(v, 2) for k, v in rows.items()},
           "share": {k: round(v / wall, 3) for k, v in rows.items()}, "grid": args.grid}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
