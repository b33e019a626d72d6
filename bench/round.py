"""Wall time of one smoke round, by stage, and the fraction spent in Prefect + MLflow.

    python -m bench.round [--profile smoke] [--set KEY=VALUE ...] [--checkpoint DIR] [--cold] [--order ab|ba|abba]

By default the round is the loop's steady state: the deployed model's measure stage is served
from its earlier evaluation (here W_base's round-0 row, which the pretrain flow measures and
caches; in the loop, the previous round's evaluation), as in `make demo` and in every round
after a lineage's first. Only that measure is reused; every other stage runs. W_base's measure
is run once beforehand and timed (`measure_s`); `cold_round_s` adds it to the round. `--cold`
reads no cache at all: every stage of the round runs, the measure included.

Each on a fresh local Dask cluster (same worker count, same cores; imports and the policy
loaded in every worker first, env pools empty, as in a flow run):
1. the round as a plain function call (`sentinel.secl.round.run_round`, which the flow wraps):
   measure -> select (sequential, own seeds) -> collect (+ the boundary's "before" top-up beside
   it) -> train -> fuse -> evaluate (+ top-up, + the videos' episodes and MP4s beside it, not
   logged) -> verdict, its jobs on a plain Dask client (`client.submit` of the same job functions,
   in the flow's order) and its results to the no-op logger: no Prefect, no MLflow;
2. the same round through the `secl` flow (Prefect test server, MLflow SQLite store, a fresh
   task cache: only what this run cached itself is reused), timed by stage inside the flow.
orchestration_fraction = (flow round - bare round) / flow round. The two rounds run one after
the other, bare first (`--order ab`, the default; `ba`: the flow first), so a host whose speed
drifts between them biases the fraction. `--order abba` runs bare, flow, flow, bare, each round
in its own process with its own store, cache and cluster (`--only`), and reports the mean of
each kind, so a linear drift cancels; `pair_fractions` are the two orders' own fractions
(bare-flow, then flow-bare), and the fraction is worth reporting where they agree.
`steal_bare` / `steal_flow`: the share of CPU time the hypervisor
gave to other guests during each (/proc/stat), the mark of a noisy host: compare rounds only
where it is low. `cpu_s_bare` / `cpu_s_flow`: CPU seconds each round used, by process: `driver`
(this process: the flow engine, MLflow's client and SQLite store, the Dask scheduler and nannies),
`workers` (the Dask workers, where the episodes run) and `server` (the Prefect test server): on a
2-core host whatever the driver and server use beside the workers is taken from them.
Last line: JSON with `round_s` (the flow round; with `abba` the mean of the two) and
`orchestration_fraction`.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ABBA = ["bare", "flow", "flow", "bare"]


def cpu_times() -> list[int] | None:
    """The machine's aggregate CPU jiffies (/proc/stat: user .. steal), None where it is absent."""
    try:
        with open("/proc/stat") as f:
            return [int(x) for x in f.readline().split()[1:9]]
    except OSError:
        return None


def steal_fraction(before: list[int] | None, after: list[int] | None) -> float | None:
    """Share of CPU time the hypervisor gave to others between two `cpu_times` (a noisy host's mark)."""
    if before is None or after is None:
        return None
    d = [b - a for a, b in zip(before, after)]
    return round(d[7] / max(sum(d), 1), 3)


def process_cpu(worker_pids: set[int]) -> dict[str, float]:
    """CPU seconds (user + system) used so far by this process ("driver": the flow, MLflow's client,
    the Dask scheduler and nannies), the Dask `worker_pids`, and every other descendant ("server":
    the Prefect test server and its helpers)."""
    import psutil

    me = psutil.Process()
    out = {"driver": 0.0, "workers": 0.0, "server": 0.0}
    for proc in [me, *me.children(recursive=True)]:
        try:
            t = proc.cpu_times()
        except psutil.Error:  # ended between the listing and the read
            continue
        role = "driver" if proc.pid == me.pid else "workers" if proc.pid in worker_pids else "server"
        out[role] += t.user + t.system
    return out


def cpu_used(before: dict[str, float], after: dict[str, float]) -> dict[str, float]:
    return {k: round(after[k] - before[k], 1) for k in before}


def local_cluster(n_workers: int):
    """A fresh local Dask cluster, one per round, as each flow run starts its own: env pools start empty."""
    from distributed import LocalCluster

    return LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                        host="127.0.0.1")


def warm(dask, checkpoint: str) -> None:
    """Imports and the policy in every worker (not timed in any round); no env pools."""
    from sentinel import workers

    dask.gather([dask.submit(workers.deployed_policy, checkpoint, workers=[w], pure=False)
                 for w in dask.scheduler_info()["workers"]])


def bare_round(client, cfg, checkpoint: str, settings, work: Path, before=None):
    """The flow's round as plain calls: `sentinel.secl.round.run_round`, the function the flow
    wraps, on the Dask `client` (the same jobs, submitted in the same order) with the no-op logger
    (no Prefect, no MLflow); its `RoundResult` (seconds by stage, the gate's judgement).
    `before`: the deployed model's measure, already run (the steady state); None: run it."""
    from sentinel.checkpoint import checkpoint_digest
    from sentinel.secl.executor import DaskClient, Model
    from sentinel.secl.log import NullLog
    from sentinel.secl.round import run_round

    deployed = Model(checkpoint, checkpoint_digest(checkpoint))
    return run_round(cfg, settings, deployed, 1, work / "bare", DaskClient(client), NullLog(), before=before)


def gate_summary(promote: bool, reason: str, test: dict | None) -> dict:
    """The gate's decision in the benchmark's JSON line: promoted, the pairs its test used, why."""
    return {"promote": promote, "pairs": test and test["n"], "capped": test and test["capped"], "reason": reason}


def combine(rounds: list[dict]) -> dict:
    """The `abba` figures from its four rounds (`--only`'s JSON lines, in the order run): each
    kind's mean round and stages, the fraction of the means, and each order's own fraction."""
    by = {kind: [r for r in rounds if r["role"] == kind] for kind in ("bare", "flow")}
    mean = {kind: sum(r["round_s"] for r in rs) / len(rs) for kind, rs in by.items()}

    def stages(rs: list[dict]) -> dict[str, float]:
        keys = sorted({k for r in rs for k in r["stages_s"]})
        return {k: round(sum(r["stages_s"].get(k, 0.0) for r in rs) / len(rs), 2) for k in keys}

    def fraction(bare: float, flow: float) -> float:
        return round((flow - bare) / flow, 3)

    pairs = [rounds[i:i + 2] for i in range(0, len(rounds), 2)]
    return {"round_s": round(mean["flow"], 2), "bare_round_s": round(mean["bare"], 2),
            "orchestration_fraction": fraction(mean["bare"], mean["flow"]),
            "pair_fractions": [fraction(*(next(r["round_s"] for r in p if r["role"] == k) for k in ("bare", "flow")))
                               for p in pairs],
            "order": ", ".join(r["role"] for r in rounds), "rounds_s": [r["round_s"] for r in rounds],
            "steal": [r["steal"] for r in rounds], "cpu_s": [r["cpu_s"] for r in rounds],
            "stages_flow_s": stages(by["flow"]), "stages_bare_s": stages(by["bare"]),
            "status_flow": [r.get("status") for r in by["flow"]], "gates": [r["gate"] for r in rounds]}


def abba(rest: list[str], profile: str) -> dict:
    """Bare, flow, flow, bare: each `python -m bench.round REST --only KIND` in its own process (its
    own temporary store, task cache and clusters), its output passed through; `combine`d."""
    rounds, t0 = [], time.perf_counter()
    for i, kind in enumerate(ABBA):
        print(f"== round {i + 1} of {len(ABBA)}: {kind}", flush=True)
        proc = subprocess.Popen([sys.executable, "-m", "bench.round", *rest, "--only", kind], stdout=subprocess.PIPE,
                                text=True)
        last = ""
        for line in proc.stdout:
            print(line, end="", flush=True)
            last = line if line.strip() else last
        if proc.wait() != 0:
            raise SystemExit(f"bench.round: the {kind} round ({i + 1} of {len(ABBA)}) failed (exit {proc.returncode})")
        rounds.append(json.loads(last))
    out = {**combine(rounds), "mode": rounds[0]["mode"], "profile": profile,
           "minutes": round((time.perf_counter() - t0) / 60, 1)}
    print(f"bare {out['bare_round_s']:.2f} s, flow {out['round_s']:.2f} s (means of two each, {out['order']}); "
          f"orchestration_fraction {out['orchestration_fraction']:.3f} (bare-flow {out['pair_fractions'][0]:.3f}, "
          f"flow-bare {out['pair_fractions'][1]:.3f})")
    print(json.dumps(out))
    return out


def main(argv: list[str] | None = None) -> dict:
    from sentinel import overrides as ov
    from sentinel.config import loop_config, profile_names

    ap = argparse.ArgumentParser(prog="python -m bench.round")
    ov.add_arguments(ap, profile_names(), default="smoke")
    ap.add_argument("--checkpoint", default=None, help="W_base to start from (default: the committed smoke policy)")
    ap.add_argument("--cold", action="store_true",
                    help="read no cache: the round's measure runs too (default: served from W_base's round-0 row)")
    ap.add_argument("--order", choices=["ab", "ba", "abba"], default="ab",
                    help="ab: the bare round, then the flow's; ba: the flow's first; abba: bare, flow, flow, bare, "
                         "each in its own process, the means reported (a drift of the host's speed cancels)")
    ap.add_argument("--only", choices=["bare", "flow"], default=None, help=argparse.SUPPRESS)  # one round of abba's
    args = ap.parse_args(argv)
    try:
        loop_config(args.profile, args.overrides)  # bad overrides fail before anything starts
    except ValueError as e:
        ap.error(str(e))
    if args.order == "abba" and args.only is None:
        rest = ["--profile", args.profile, *(a for o in args.overrides for a in ("--set", o)),
                *(["--checkpoint", args.checkpoint] if args.checkpoint else []), *(["--cold"] if args.cold else [])]
        return abba(rest, args.profile)
    tmp = Path(tempfile.mkdtemp(prefix="secl-bench-round-"))
    os.environ.update(PREFECT_HOME=str(tmp / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(tmp / "storage"),
                      SECL_CACHE=str(tmp / "cache"), SECL_WORK_DIR=str(tmp / "work"),
                      PREFECT_SERVER_ANALYTICS_ENABLED="false", MLFLOW_DISABLE_TELEMETRY="true",
                      # cold: no cache hits, every stage really runs; steady: the store starts empty, so only
                      # what this run itself cached (W_base's round-0 measure, by the pretrain flow) is reused
                      PREFECT_TASKS_REFRESH_CACHE="true" if args.cold else "false")
    from distributed import Client
    from mlflow.tracking import MlflowClient
    from prefect.testing.utilities import prefect_test_harness

    from envs.settings import load_grid
    from flows.pretrain import pretrain
    from flows.secl import secl
    from sentinel.config import SMOKE_CHECKPOINT, TrackingConfig
    from sentinel.secl.executor import DaskClient, Model
    from sentinel.secl.measure import grid_settings, measure

    uri = f"sqlite:///{tmp}/mlflow.db"
    MlflowClient(uri, uri).create_experiment("bench", artifact_location=str(tmp / "artifacts"))
    tracking = TrackingConfig(tracking_uri=uri, experiment="bench", model_name="bench-policy").model_dump()
    # evaluate_online is a diagnostic the bare round does not run: off, so both do the same work
    changes = {**ov.as_mapping(args.overrides), "tracking": tracking, "evaluate_online": False}
    loop = loop_config(args.profile, changes)
    settings = grid_settings(load_grid(loop.grid), loop.eval_episodes)
    checkpoint = str(Path(args.checkpoint or SMOKE_CHECKPOINT).resolve())

    def cluster():
        return local_cluster(loop.runner.n_workers)

    roles: dict[str, dict[str, float]] = {}  # "bare" / "flow" -> `cpu_used` by process role
    gates: dict[str, dict | None] = {}       # "bare" / "flow" -> the gate's decision

    def run_bare() -> tuple[dict[str, float], float | None, float | None]:
        with cluster() as c, Client(c) as dask:
            warm(dask, checkpoint)
            before, measure_s = None, None
            if not args.cold:  # W_base's measure, which the steady-state round reuses (timed, not in the round)
                t0 = time.perf_counter()
                before = measure(DaskClient(dask), Model(checkpoint), settings, loop.timeouts.task_s, loop.rollout)
                measure_s = time.perf_counter() - t0
            cpu0, pids = cpu_times(), set(dask.run(os.getpid).values())
            proc0 = process_cpu(pids)
            done = bare_round(dask, loop, checkpoint, settings, tmp, before)
            roles["bare"] = cpu_used(proc0, process_cpu(pids))
            j = done.judgement
            gates["bare"] = j and gate_summary(j.promote, j.reason, j.test and j.test.as_dict())
            return done.seconds, measure_s, steal_fraction(cpu0, cpu_times())

    def run_flow() -> tuple[dict, float | None]:
        with prefect_test_harness(server_startup_timeout=120):
            with cluster() as c, Client(c):  # registers W_base and its round-0 row (not timed)
                pretrain(profile=args.profile, overrides={"tracking": tracking, "checkpoint": checkpoint,
                                                          "runner.address": c.scheduler_address})
            with cluster() as c, Client(c) as dask:
                warm(dask, checkpoint)
                cpu0, pids = cpu_times(), set(dask.run(os.getpid).values())
                proc0 = process_cpu(pids)
                result = secl(profile=args.profile,
                              overrides={**changes, "runner.address": c.scheduler_address})["rounds"][0]
                roles["flow"] = cpu_used(proc0, process_cpu(pids))
                g = result.get("gate")
                gates["flow"] = g and gate_summary(g["promote"], g["reason"], g["test"])
                return result, steal_fraction(cpu0, cpu_times())

    if args.only is not None:  # one round of `abba`'s, in its own process: its JSON line
        if args.only == "bare":
            stages, measure_s, steal = run_bare()
            total, extra = sum(stages.values()), {"measure_s": measure_s and round(measure_s, 2)}
        else:
            out, steal = run_flow()
            stages, total, extra = out["seconds"], out["round_seconds"], {"status": out["status"]}
        one = {"role": args.only, "round_s": round(total, 2), "stages_s": {k: round(v, 2) for k, v in stages.items()},
               "steal": steal, "cpu_s": roles[args.only], "gate": gates[args.only],
               "mode": "cold" if args.cold else "steady", **extra}
        print(json.dumps(one))
        return one
    if args.order == "ba":
        out, flow_steal = run_flow()
        bare, measure_s, bare_steal = run_bare()
    else:
        bare, measure_s, bare_steal = run_bare()
        out, flow_steal = run_flow()
    bare_s = sum(bare.values())
    flow_stages = out["seconds"]
    round_s = out["round_seconds"]
    print(f"{'stage':16s} {'bare s':>8s} {'flow s':>8s}")
    for k in ["deploy", "measure", "select_boundary", "collect", "train_adapter", "fuse",
              "evaluate", "videos", "verdict", "register"]:
        print(f"{k:16s} {bare.get(k, 0.0):8.2f} {flow_stages.get(k, 0.0):8.2f}")
    print(f"{'total':16s} {bare_s:8.2f} {round_s:8.2f}   (flow round status: {out['status']})")
    for name, used in roles.items():
        print(f"CPU seconds of the {name} round: " + ", ".join(f"{k} {v:.1f}" for k, v in used.items()))
    for name, g in gates.items():
        print(f"gate of the {name} round: {g['reason'] if g else 'not judged'}")
    if measure_s is not None:
        print(f"W_base's measure (run beforehand, reused by both rounds): {measure_s:.1f} s")
        # a cached measure still costs its task runs (about 6 s for 19 settings): only a measure long
        # enough to tell a rerun from those (not the smoke profile's 3-4 s) is checked
        if measure_s >= 20.0 and flow_stages.get("measure", 0.0) > 0.5 * measure_s:
            print("warning: the flow round's measure was not served from the cache (it ran again)")
    cold_s = round_s + (measure_s or 0.0)
    result = {"round_s": round(round_s, 2), "bare_round_s": round(bare_s, 2),
              "orchestration_fraction": round((round_s - bare_s) / round_s, 3),
              "mode": "cold" if args.cold else "steady",
              "order": "flow, bare" if args.order == "ba" else "bare, flow",
              "measure_s": None if measure_s is None else round(measure_s, 2), "cold_round_s": round(cold_s, 2),
              "steal_bare": bare_steal, "steal_flow": flow_steal,
              "cpu_s_bare": roles.get("bare"), "cpu_s_flow": roles.get("flow"),
              "stages_flow_s": {k: round(v, 2) for k, v in flow_stages.items()},
              "stages_bare_s": {k: round(v, 2) for k, v in bare.items()}, "profile": args.profile,
              "gate_bare": gates.get("bare"), "gate_flow": gates.get("flow")}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
