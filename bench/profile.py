"""Where the measure stage's rollout time goes, by component (docs/benchmarks.md).

    python -m bench.profile [--grid default] [--checkpoint DIR] [--episodes 8] [--envs 8] [--settings ...]
                            [--engines eager,compiled]

Runs `workers.measure_setting` (the Sentinel policy, `on_demand`, K envs side by side) on each
setting in this process, with a timer around each component. Times are exclusive: a component's
own time, without the tracked components it calls. `python, other` is the wall time no timer
claims (the rollout loop, ManiSkill's own Python around its calls, wrappers, tensor glue).
Prefect, Dask and MLflow are not in this process: `python -m bench.round` gives their share
(`orchestration_fraction`). With several `--engines` (`rollout.engine`), each runs the same
episodes, setting by setting in turn, after a warm-up of K episodes that compiles its kernels
(not timed; its time is `compile_s`), and `policy_ms_per_step` (the policy's components per env step) is compared:
`policy_speedup` is the first engine's over each other's. Last line: JSON with each engine's
components' seconds and shares.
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
    "policy: action sampling (flow integration)": [("sentinel.policy:SentinelPolicy", "integrate"),
                                                       ("sentinel.engine:CompiledKernels", "integrate")],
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


def profile_engines(timers: Timers, checkpoint: str, settings: list, episodes: int,
                    rollouts: list[RolloutConfig]) -> list[dict]:
    """Each setting under each rollout config in turn (interleaved, so the machine's drift hits all
    alike), after an untimed warm-up of K episodes per config; each config's timer figures."""
    from sentinel import engine, workers

    warm, compile_s = [], []
    for rollout in rollouts:
        t0 = time.perf_counter()
        before = engine.compile_seconds()
        workers.measure_setting(checkpoint, settings[0], rollout.envs_per_worker, seed_offset=10_000,
                                rollout=rollout)  # warm-up: K episodes, its kernels compiled
        warm.append(time.perf_counter() - t0)
        compile_s.append(engine.compile_seconds() - before)
    own = [defaultdict(float) for _ in rollouts]
    calls = [defaultdict(int) for _ in rollouts]
    wall, steps, eps = [0.0] * len(rollouts), [0] * len(rollouts), [0] * len(rollouts)
    for s in settings:
        for i, rollout in enumerate(rollouts):
            timers.own, timers.calls = own[i], calls[i]
            t0 = time.perf_counter()
            r = workers.measure_setting(checkpoint, s, episodes, rollout=rollout)
            wall[i] += time.perf_counter() - t0
            steps[i] += round(r.mean_steps * r.episodes)
            eps[i] += r.episodes
            print(f"  [{rollout.engine}] {s.name:28s} SR {r.sr:.2f}  {r.mean_steps:5.1f} steps/episode  "
                  f"{r.seconds:6.1f} s", flush=True)
    out = []
    for i, rollout in enumerate(rollouts):
        rows = dict(sorted(own[i].items(), key=lambda kv: -kv[1]))
        rows["python, other (rollout loop, wrappers, glue)"] = wall[i] - sum(rows.values())
        policy_s = sum(v for k, v in rows.items() if k.startswith("policy:"))
        out.append({"engine": rollout.engine, "wall_s": round(wall[i], 2), "episodes": eps[i], "steps": steps[i],
                    "steps_per_s": round(steps[i] / wall[i], 1), "warmup_s": round(warm[i], 1),
                    "compile_s": round(compile_s[i], 1),
                    "policy_ms_per_step": round(1000 * policy_s / max(steps[i], 1), 3),
                    "components_s": {k: round(v, 2) for k, v in rows.items()},
                    "share": {k: round(v / wall[i], 3) for k, v in rows.items()}})
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.profile", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="default")
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--episodes", type=int, default=30, help="episodes per setting (the default grid's budget)")
    ap.add_argument("--envs", type=int, default=RolloutConfig().envs_per_worker, help="K envs side by side")
    ap.add_argument("--settings", nargs="*", default=None, help="default: every setting of the grid")
    ap.add_argument("--engines", default=RolloutConfig().engine,
                    help="comma-separated rollout.engine values, run in turn on the same episodes")
    args = ap.parse_args(argv)
    engines = [e for e in args.engines.split(",") if e]
    from sentinel.engine import ENGINES

    if not engines or any(e not in ENGINES for e in engines):
        ap.error(f"--engines: each one of {', '.join(ENGINES)}, got {args.engines!r}")
    torch.set_num_threads(1)
    from sentinel import workers

    timers = Timers()
    install(timers)
    grid = load_grid(args.grid)
    settings = [grid[n] for n in args.settings] if args.settings else list(grid.settings)
    workers.deployed_policy(args.checkpoint)
    runs = profile_engines(timers, args.checkpoint, settings, args.episodes,
                           [RolloutConfig(envs_per_worker=args.envs, engine=e) for e in engines])
    for r in runs:
        print(f"\n[{r['engine']}] {r['episodes']} episodes, {r['steps']} env steps, {r['wall_s']:.1f} s "
              f"({r['steps_per_s']:.1f} steps/s), K = {args.envs}, one process, one thread; policy "
              f"{r['policy_ms_per_step']:.2f} ms per env step; warm-up episode {r['warmup_s']:.1f} s "
              f"(compiling {r['compile_s']:.1f} s)\n")
        print("| component | seconds | share | per env step |")
        print("|---|---|---|---|")
        for label, sec in r["components_s"].items():
            print(f"| {label} | {sec:.1f} | {sec / r['wall_s']:.0%} | {1000 * sec / max(r['steps'], 1):.2f} ms |")
    first = runs[0]
    out = dict(first)  # the first engine's figures at the top level, as before
    out |= {"envs": args.envs, "grid": args.grid, "engines": runs,
            "policy_speedup": {r["engine"]: round(first["policy_ms_per_step"] / r["policy_ms_per_step"], 2)
                               for r in runs[1:] if r["policy_ms_per_step"] > 0}}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
