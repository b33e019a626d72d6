"""Measure-stage throughput: the Sentinel policy in the loop vs the raw simulator, 1 vs 2 workers.

    python -m bench.rollout [--grid default] [--checkpoint DIR] [--episodes 8] [--envs 8] [--sweep]

1. In this process (one thread), per setting: the measure stage's own episodes
   (`run_episodes`, the Sentinel policy `on_demand`, K envs side by side, seeds as the stage
   uses them), then raw simulation: the same settings, seeds and episode lengths, with random
   actions in one env. policy_vs_raw = raw seconds / policy seconds for the same env steps.
2. The measure stage itself (`workers.measure_setting`, one task per setting) on a local Dask
   cluster of 1 and then 2 worker processes, each warmed up first (imports, policy, env pools):
   two_worker_speedup and episodes_per_s (2 workers).
With --sweep, step 1 also runs K = 1, 2, 4, 8, 16 on the first three settings (how K was chosen).
Last line: JSON with `policy_vs_raw`, `two_worker_speedup`, `episodes_per_s`.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from envs.factory import make_env
from envs.settings import load_grid
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig


def policy_episodes(policy, setting, episodes: int, k: int):
    """The measure stage's episodes of `setting` with K envs (built before the clock starts)."""
    from sentinel.controller import SentinelController
    from sentinel.rollout import run_episodes

    envs = [make_env(setting) for _ in range(k)]
    try:
        for e in envs:
            e.reset(seed=setting.seed)
        ctl = SentinelController(policy, policy.cfg, setting.instruction, flow_steps=RolloutConfig().flow_steps)
        t0 = time.perf_counter()
        rolls = run_episodes(envs, ctl, setting, [setting.seed + i for i in range(episodes)])
        return rolls, time.perf_counter() - t0
    finally:
        for e in envs:
            e.close()


def raw_seconds(setting, rolls) -> float:
    """Random actions in one env, over the same seeds and episode lengths."""
    env = make_env(setting)
    try:
        env.reset(seed=setting.seed)
        space = env.action_space
        space.seed(setting.seed)
        t0 = time.perf_counter()
        for r in rolls:
            env.reset(seed=r.env_seed)
            for _ in range(r.steps):
                env.step(torch.as_tensor(space.sample()).reshape(1, -1))
        return time.perf_counter() - t0
    finally:
        env.close()


def _measure(args):
    from sentinel import workers

    checkpoint, setting, episodes, offset = args
    r = workers.measure_setting(checkpoint, setting, episodes, seed_offset=offset)
    return r.episodes, r.mean_steps * r.episodes


def dask_throughput(n_workers: int, checkpoint: str, settings, episodes: int) -> tuple[float, float]:
    """(episodes/s, steps/s) of the measure stage, one task per setting, on n_workers processes."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        # warm-up: every worker loads the policy and builds its env pool for every setting
        warm = [client.map(_measure, [(checkpoint, s, episodes, 90_000) for s in settings], workers=[w],
                           pure=False, allow_other_workers=False) for w in client.scheduler_info()["workers"]]
        client.gather([f for fs in warm for f in fs])
        t0 = time.perf_counter()
        # longest first, started in that order (Dask priorities, as sentinel.secl.executor.submit_in_order does):
        # tasks submitted at once would otherwise start in an arbitrary order
        longest_first = sorted(settings, key=lambda s: -s.max_episode_steps * s.episodes)
        out = client.gather([client.submit(_measure, (checkpoint, s, episodes, 0), pure=False, priority=-i)
                             for i, s in enumerate(longest_first)])
        dt = time.perf_counter() - t0
    return sum(e for e, _ in out) / dt, sum(s for _, s in out) / dt


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.rollout", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="default")
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--episodes", type=int, default=8, help="episodes per setting")
    ap.add_argument("--envs", type=int, default=RolloutConfig().envs_per_worker, help="K envs side by side")
    ap.add_argument("--sweep", action="store_true", help="also time K = 1, 2, 4, 8, 16 on three settings")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    from sentinel.workers import deployed_policy

    settings = list(load_grid(args.grid).settings)
    policy = deployed_policy(args.checkpoint)
    pol_s = raw_s = 0.0
    steps = 0
    for s in settings:
        rolls, p = policy_episodes(policy, s, args.episodes, args.envs)
        r = raw_seconds(s, rolls)
        n = sum(x.steps for x in rolls)
        pol_s, raw_s, steps = pol_s + p, raw_s + r, steps + n
        print(f"{s.name:28s} {n:5d} steps: policy (K={args.envs}) {n / p:6.1f} steps/s | raw {n / r:6.1f} | "
              f"policy/raw {r / p:.3f}", flush=True)
    sweep = {}
    if args.sweep:
        for k in (1, 2, 4, 8, 16):
            t = sum(policy_episodes(policy, s, 16, k)[1] for s in settings[:3])
            sweep[k] = t
            print(f"K={k:2d}: {t:6.1f} s for 16 episodes x 3 settings", flush=True)
    one_eps, one = dask_throughput(1, args.checkpoint, settings, args.episodes)
    two_eps, two = dask_throughput(2, args.checkpoint, settings, args.episodes)
    print(f"measure stage on Dask: 1 worker {one:.1f} steps/s ({one_eps:.2f} episodes/s), "
          f"2 workers {two:.1f} steps/s ({two_eps:.2f} episodes/s)")
    out = {"policy_vs_raw": round(raw_s / pol_s, 3), "two_worker_speedup": round(two / one, 3),
           "episodes_per_s": round(two_eps, 2), "one_worker_episodes_per_s": round(one_eps, 2),
           "policy_steps_per_s": round(steps / pol_s, 1), "raw_steps_per_s": round(steps / raw_s, 1),
           "two_worker_steps_per_s": round(two, 1), "envs_per_worker": args.envs,
           "k_sweep_s": {str(k): round(v, 1) for k, v in sweep.items()},
           "grid": args.grid, "episodes_per_setting": args.episodes, "settings": len(settings)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
