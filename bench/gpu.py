"""The GPU rollout path against the CPU path, on the same settings (one prepared script).

    python -m bench.gpu [--grid default] [--settings ...] [--gpu-episodes 128] [--cpu-episodes 16]

Per setting, the measure stage's worker function (`workers.measure_setting`, Sentinel policy
`on_demand`): once with `rollout.backend=cpu` (K = rollout.envs_per_worker CPU envs in this process) and once with
`rollout.backend=gpu` (all episodes of the setting as one `physx_cuda` batch, one sampler seed
per env). Each path is warmed up first (env construction and GPU initialisation are not timed).
Episodes per second of each and their ratio; SRs side by side (the two simulators differ, so
SRs agree only within sampling error). Needs CUDA; on a machine without it, prints why and
exits 0. Runs in a few minutes on one GPU. Last line: JSON with `gpu_vs_cpu_episodes_per_s`.
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from envs.settings import load_grid
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig


def timed(checkpoint, setting, episodes: int, rollout: RolloutConfig):
    from sentinel import workers

    workers.measure_setting(checkpoint, setting, min(episodes, rollout.envs_per_worker) if rollout.backend == "cpu"
                            else episodes, seed_offset=90_000, rollout=rollout)  # warm-up: envs, CUDA context
    t0 = time.perf_counter()
    r = workers.measure_setting(checkpoint, setting, episodes, rollout=rollout)
    return r, time.perf_counter() - t0


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.gpu", description=__doc__.split("\n\n")[0])
    ap.add_argument("--grid", default="default")
    ap.add_argument("--settings", nargs="*", default=["pick_nominal", "push_nominal", "stack_nominal"])
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--gpu-episodes", type=int, default=128, help="episodes per setting, one GPU batch")
    ap.add_argument("--cpu-episodes", type=int, default=16, help="episodes per setting on the CPU path")
    args = ap.parse_args(argv)
    if not torch.cuda.is_available():
        out = {"skipped": "torch.cuda.is_available() is False: no GPU on this machine"}
        print(json.dumps(out))
        return out
    torch.set_num_threads(1)
    grid = load_grid(args.grid)
    cpu_eps = gpu_eps = 0.0
    cpu_n = gpu_n = 0
    rows = []
    for name in args.settings:
        s = grid[name]
        rc, tc = timed(args.checkpoint, s, args.cpu_episodes, RolloutConfig(backend="cpu"))
        rg, tg = timed(args.checkpoint, s, args.gpu_episodes, RolloutConfig(backend="gpu"))
        cpu_eps, cpu_n, gpu_eps, gpu_n = cpu_eps + tc, cpu_n + rc.episodes, gpu_eps + tg, gpu_n + rg.episodes
        rows.append({"setting": name, "cpu_episodes_per_s": round(rc.episodes / tc, 2),
                     "gpu_episodes_per_s": round(rg.episodes / tg, 2), "cpu_sr": round(rc.sr, 3),
                     "gpu_sr": round(rg.sr, 3), "cpu_episodes": rc.episodes, "gpu_episodes": rg.episodes})
        print(f"{name:24s} cpu {rc.episodes / tc:7.2f} episodes/s (SR {rc.sr:.2f}, n={rc.episodes}) | "
              f"gpu {rg.episodes / tg:7.2f} episodes/s (SR {rg.sr:.2f}, n={rg.episodes})", flush=True)
    out = {"gpu_vs_cpu_episodes_per_s": round((gpu_n / gpu_eps) / (cpu_n / cpu_eps), 2),
           "cpu_episodes_per_s": round(cpu_n / cpu_eps, 2), "gpu_episodes_per_s": round(gpu_n / gpu_eps, 2),
           "device": torch.cuda.get_device_name(0), "settings": rows}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
