"""Per-action latency of the Sentinel policy: on-demand reasoning vs never vs every step.

    python -m bench.latency [--checkpoint DIR] [--grid default] [--settings pick_nominal ...] [--episodes 4]

The three inference modes of `SentinelController` run side by side in one process, on the same
episodes (same env seeds, same sampler seeds), interleaved episode by episode so machine noise
hits them alike. Only the policy's time is counted (the `act` calls: encoder, monitor, thoughts,
flow sampling), not the simulator's. Modes:

* sentinel (`on_demand`): Algorithm 1: monitor at every policy call, think only when not Normal;
* base (`never`): no monitor, no thoughts (the flow-matching policy alone, like PI0);
* always: the policy is called and thinks at every env step (ECoT-style reasoning per action);
* sentinel_nodraft: `on_demand` with every thought decoded token by token (no drafts: plain
  greedy decoding); its thoughts and actions must equal the Sentinel's;
* sentinel_reuse: `on_demand` with `thought_reuse` (a row whose status repeats its last
  thought's, memory unchanged, re-applies that thought instead of generating it): not Algorithm 1;
* sentinel_compiled, base_compiled, always_compiled: the first three with `engine='compiled'`
  (sentinel/engine.py; compiled during the warm-up episode, which is not counted).

`draft_speedup` is sentinel_nodraft / sentinel per action, and `draft_mismatched_episodes` the
episodes where the two differ in any thought, length or outcome (it must be 0).
`compiled_speedup` is sentinel / sentinel_compiled per action, `overhead_ratio_compiled` and
`speedup_vs_always_compiled` the two ratios below among the compiled modes, and
`engine_mismatched_episodes` the episodes where sentinel and sentinel_compiled differ in any
thought, length or outcome (float64 rounding differs between the engines, so it can be > 0).
`thought_repeat_fraction` is the share of the Sentinel's generated thoughts that equal the same
row's previous thought for the same status (what `thought_reuse` saves).

Last line: JSON with `sentinel_ms`, `base_ms`, `always_ms`, `overhead_ratio` (sentinel / base,
target <= 1.5, the paper's 13 ms vs 8.5 ms), `speedup_vs_always` (always / sentinel, target >= 10), \
`reasoning_call_fraction`
(share of the Sentinel's policy calls that generated a thought) and `reasoning_step_fraction`
(share of env steps on which a thought was generated).
"""
from __future__ import annotations

import argparse
import json
import time

import torch

from envs.factory import make_env
from envs.settings import load_grid
from sentinel.checkpoint import load_deployed
from sentinel.config import SMOKE_CHECKPOINT, RolloutConfig
from sentinel.controller import SentinelController

MODES = {"sentinel": "on_demand", "base": "never", "always": "always", "sentinel_reuse": "on_demand",
         "sentinel_nodraft": "on_demand", "sentinel_compiled": "on_demand", "base_compiled": "never",
         "always_compiled": "always"}


def run_episode(env, ctl: SentinelController, setting, seed: int) -> dict:
    obs, _ = env.reset(seed=seed)
    ctl.reset(seed)
    policy_s, steps, success = 0.0, 0, False
    for _ in range(setting.max_episode_steps):
        t0 = time.perf_counter()
        action = ctl.act(torch.as_tensor(obs).float())
        policy_s += time.perf_counter() - t0
        obs, _, terminated, truncated, info = env.step(action)
        steps += 1
        success = bool(info["success"][0])
        if success or bool(terminated[0]) or bool(truncated[0]):
            break
    return {"policy_s": policy_s, "steps": steps, "success": success, "calls": ctl.calls,
            "reasoning_calls": ctl.reasoning_calls, "tokens": ctl.thought_tokens, "thinking_rows": ctl.thinking_rows,
            "repeats": ctl.repeats, "log": [r.line() for r in ctl.log]}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.latency", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--grid", default="default")
    ap.add_argument("--settings", nargs="*", default=["pick_nominal", "push_nominal", "pull_nominal", "stack_nominal"])
    ap.add_argument("--episodes", type=int, default=4, help="episodes per setting (each run in every mode)")
    ap.add_argument("--precision", choices=["float64", "float32"], default="float64", help="inference precision")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # as in the measure workers: one sim + one small model per process
    policy = load_deployed(args.checkpoint)
    grid = load_grid(args.grid)
    settings = [grid[name] for name in args.settings]
    totals = {m: {"policy_s": 0.0, "steps": 0, "success": 0, "calls": 0, "reasoning_calls": 0, "tokens": 0,
                  "thinking_rows": 0, "repeats": 0} for m in MODES}
    example: list[str] = []
    mismatched = engine_mismatched = 0  # episodes whose thoughts, length or outcome differ: drafts, engines
    for setting in settings:
        env = make_env(setting)
        try:
            ctls = {m: SentinelController(policy, policy.cfg, setting.instruction, reasoning=r,
                                          precision=args.precision, thought_reuse=m == "sentinel_reuse",
                                          drafts=m != "sentinel_nodraft",
                                          engine="compiled" if m.endswith("_compiled") else "eager", batch_rows=1,
                                          flow_steps=RolloutConfig().flow_steps)
                    for m, r in MODES.items()}
            for m in ("sentinel", *(m for m in MODES if m.endswith("_compiled"))):
                run_episode(env, ctls[m], setting, setting.seed)  # warm-up (and compiling), not counted
            for i in range(args.episodes):
                logs = {}
                for m, ctl in ctls.items():
                    r = run_episode(env, ctl, setting, setting.seed + 10_000 + i)
                    logs[m] = (r["log"], r["steps"], r["success"])
                    for k in totals[m]:
                        totals[m][k] += r[k]
                    if m == "sentinel" and not example:
                        example = [f"{setting.name}: " + line for line in r["log"]]
                mismatched += logs["sentinel"] != logs["sentinel_nodraft"]
                engine_mismatched += logs["sentinel"] != logs["sentinel_compiled"]
        finally:
            env.close()
        ms = {m: 1000 * t["policy_s"] / max(t["steps"], 1) for m, t in totals.items()}
        print(f"{setting.name}: running ms/action " + ", ".join(f"{m} {v:.2f}" for m, v in ms.items()), flush=True)
    ms = {m: 1000 * t["policy_s"] / max(t["steps"], 1) for m, t in totals.items()}
    s = totals["sentinel"]
    out = {
        "sentinel_ms": round(ms["sentinel"], 3), "base_ms": round(ms["base"], 3), "always_ms": round(ms["always"], 3),
        "overhead_ratio": round(ms["sentinel"] / ms["base"], 3),
        "speedup_vs_always": round(ms["always"] / ms["sentinel"], 2),
        "reasoning_call_fraction": round(s["reasoning_calls"] / max(s["calls"], 1), 3),
        "reasoning_step_fraction": round(s["reasoning_calls"] / max(s["steps"], 1), 3),
        "thought_tokens_per_episode": round(s["tokens"] / (args.episodes * len(settings)), 1),
        "thought_repeat_fraction": round(s["repeats"] / max(s["thinking_rows"], 1), 3),
        "nodraft_ms": round(ms["sentinel_nodraft"], 3),
        "draft_speedup": round(ms["sentinel_nodraft"] / ms["sentinel"], 2),
        "draft_mismatched_episodes": mismatched,
        "reuse_ms": round(ms["sentinel_reuse"], 3),
        "reuse_overhead_ratio": round(ms["sentinel_reuse"] / ms["base"], 3),
        "reuse_thought_tokens_per_episode": round(
            totals["sentinel_reuse"]["tokens"] / (args.episodes * len(settings)), 1),
        "compiled_ms": round(ms["sentinel_compiled"], 3), "base_compiled_ms": round(ms["base_compiled"], 3),
        "always_compiled_ms": round(ms["always_compiled"], 3),
        "compiled_speedup": round(ms["sentinel"] / ms["sentinel_compiled"], 2),
        "overhead_ratio_compiled": round(ms["sentinel_compiled"] / ms["base_compiled"], 3),
        "speedup_vs_always_compiled": round(ms["always_compiled"] / ms["sentinel_compiled"], 2),
        "engine_mismatched_episodes": engine_mismatched,
        "success": {m: t["success"] for m, t in totals.items()},
        "episodes_per_mode": args.episodes * len(settings),
        "steps": {m: t["steps"] for m, t in totals.items()},
        "checkpoint": str(args.checkpoint), "precision": args.precision,
    }
    print("thoughts of the first Sentinel episode:")
    for line in example:
        print("  " + line)
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
