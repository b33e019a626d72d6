"""Measure-stage throughput: policy in the loop vs the raw simulator, and 1 vs 2 workers.

    python -m bench.rollout [--grid smoke] [--checkpoint tests/data/smoke_policy] [--episodes 6]

1. In this process, on each setting: fixed-length episodes (max_episode_steps, no early stop)
   with random actions (raw simulator), with the policy choosing actions (chunked flow
   sampling, as the measure stage runs it), and with the policy's recorded actions replayed
   open loop (the same contacts and physics as the policy's episodes, without inference);
   steps/s of each, side by side. policy_vs_raw is the issue's figure; policy_vs_replay
   isolates the policy's own cost from the physics its actions cause.
2. The measure stage itself (`workers.measure_setting`) over episode shards on a local Dask
   cluster of 1 and then 2 worker processes (warmed up first): simulated steps/s of each.
Last line: JSON with `policy_vs_raw` and `two_worker_speedup`.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from envs.factory import make_env
from envs.settings import load_grid
from sentinel.checkpoint import load_deployed
from sentinel.config import SMOKE_CHECKPOINT
from sentinel.controller import SentinelController


def fixed_length_steps_per_s(setting, act, episodes: int, record: list | None = None) -> float:
    """Steps/s over `episodes` full-length episodes (env built before the clock starts)."""
    env = make_env(setting)
    env.reset(seed=setting.seed)
    steps, t0 = 0, time.perf_counter()
    try:
        for i in range(episodes):
            obs, _ = env.reset(seed=setting.seed + i)
            act.reset(setting.seed + i)
            for _ in range(setting.max_episode_steps):
                a = act(obs)
                if record is not None:
                    record.append(a)
                obs, *_ = env.step(a)
                steps += 1
    finally:
        env.close()
    return steps / (time.perf_counter() - t0)


class ReplayActor:
    """The policy's own actions, replayed open loop: the same physics, no inference."""

    def __init__(self, actions: list):
        self.actions, self.i = actions, 0

    def reset(self, seed: int) -> None:
        pass

    def __call__(self, obs):
        self.i += 1
        return self.actions[self.i - 1]


class RandomActor:
    def __init__(self, space):
        self.space = space

    def reset(self, seed: int) -> None:
        self.space.seed(seed)

    def __call__(self, obs):
        return torch.as_tensor(self.space.sample()).reshape(1, -1)


class PolicyActor:
    def __init__(self, policy, setting):
        self.ctl = SentinelController(policy, policy.cfg, setting.instruction)

    def reset(self, seed: int) -> None:
        self.ctl.reset(seed)

    def __call__(self, obs):
        return self.ctl.act(torch.as_tensor(obs))


def _shard(args):
    from sentinel import workers

    checkpoint, setting, episodes, offset = args
    r = workers.measure_setting(checkpoint, setting, episodes, seed_offset=offset)
    return r.mean_steps * r.episodes


def dask_throughput(n_workers: int, checkpoint: str, settings, episodes: int) -> float:
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                      host="127.0.0.1") as cluster, Client(cluster) as client:
        # warm-up: import, load the policy and build each setting's env once in every worker
        client.gather(client.map(_shard, [(checkpoint, s, 1, 10_000 + w) for w in range(n_workers)
                                          for s in settings], pure=False))
        # shards of episodes per setting, each in a fresh env as the measure stage runs them
        shard = max(1, episodes // 2)
        jobs = [(checkpoint, s, min(shard, episodes - i), i) for s in settings for i in range(0, episodes, shard)]
        t0 = time.perf_counter()
        steps = sum(client.gather(client.map(_shard, jobs, pure=False)))
        return steps / (time.perf_counter() - t0)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.rollout")
    ap.add_argument("--grid", default="smoke")
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--episodes", type=int, default=24, help="episodes per setting")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    settings = load_grid(args.grid).settings
    policy = load_deployed(args.checkpoint)
    raw, pol, rep = [], [], []
    for s in settings:
        env = make_env(s)
        space = env.action_space
        env.close()
        actions: list = []
        r = fixed_length_steps_per_s(s, RandomActor(space), args.episodes)
        p = fixed_length_steps_per_s(s, PolicyActor(policy, s), args.episodes, record=actions)
        q = fixed_length_steps_per_s(s, ReplayActor(actions), args.episodes)
        raw.append(r)
        pol.append(p)
        rep.append(q)
        print(f"{s.name:28s} raw (random actions) {r:6.1f} steps/s | policy {p:6.1f} | "
              f"policy's actions replayed {q:6.1f} | policy/raw {p / r:.3f} policy/replay {p / q:.3f}")
    # equal steps per setting, so the ratio of total times is the ratio of harmonic means
    hmean = lambda xs: len(xs) / sum(1 / x for x in xs)  # noqa: E731
    policy_vs_raw = hmean(pol) / hmean(raw)
    one = dask_throughput(1, args.checkpoint, settings, args.episodes)
    two = dask_throughput(2, args.checkpoint, settings, args.episodes)
    print(f"measure stage on Dask: 1 worker {one:.1f} steps/s, 2 workers {two:.1f} steps/s")
    out = {"policy_vs_raw": round(policy_vs_raw, 3), "two_worker_speedup": round(two / one, 3),
           "policy_vs_replay": round(hmean(pol) / hmean(rep), 3),
           "raw_steps_per_s": round(sum(raw) / len(raw), 1), "policy_steps_per_s": round(sum(pol) / len(pol), 1),
           "one_worker_steps_per_s": round(one, 1), "two_worker_steps_per_s": round(two, 1),
           "grid": args.grid, "episodes_per_setting": args.episodes}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
