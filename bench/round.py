"""Wall time of one smoke round, by stage, and the fraction spent in Prefect + MLflow.

    python -m bench.round [--profile smoke] [--checkpoint DIR]

Each on a fresh local Dask cluster (same worker count, same cores; imports and the policy
loaded in every worker first, env pools empty, as in a flow run):
1. the round as plain function calls: measure -> select (sequential, own seeds) -> boundary
   top-up -> collect -> train -> fuse -> evaluate (+ top-up) -> verdict (Dask `client.map` of
   the same worker functions, no Prefect, no MLflow);
2. the same round through the `secl` flow (Prefect test server, MLflow SQLite store, task
   caching disabled so every stage really runs), timed by stage inside the flow.
orchestration_fraction = (flow round - bare round) / flow round.
Last line: JSON with `round_s` (the flow round) and `orchestration_fraction`.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path


def bare_round(client, cfg, checkpoint: str, settings, work: Path) -> dict[str, float]:
    """The flow's round as plain calls: the same episodes, seeds, selection rule and training."""
    from sentinel import learn, verdict, workers
    from sentinel.boundary import select_boundary
    from sentinel.checkpoint import save_adapter_dir
    from sentinel.sequential import SequentialRule, sequential_boundary

    t: dict[str, float] = {}

    def measure(ckpt, chosen, episodes, offset, rules=None):
        return client.gather(client.map(workers.measure_setting, [ckpt] * len(chosen), chosen, episodes,
                                        [offset] * len(chosen), [cfg.rollout] * len(chosen),
                                        rules or [None] * len(chosen), pure=False))

    def topped_up(ckpt, results, names):
        extra = cfg.verdict.boundary_episodes
        chosen = [s for s in settings if s.name in names and s.episodes < extra]
        more = {r.setting: r for r in measure(ckpt, chosen, [extra - s.episodes for s in chosen],
                                               chosen[0].episodes if chosen else 0)}
        return [r.merged(more[r.setting]) if r.setting in more else r for r in results]

    t0 = time.perf_counter()
    before = measure(checkpoint, settings, [s.episodes for s in settings], 0)
    t["measure"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    sel, k = cfg.selection, cfg.rollout.envs_per_worker
    if sel.rule == "sequential":
        rules = [SequentialRule(cfg.secl.tau_low, cfg.secl.tau_high, sel.delta, sel.alpha, min(k, s.episodes),
                                s.episodes) for s in settings]
        basis = measure(checkpoint, settings, [s.episodes for s in settings], sel.seed_offset, rules)
        boundary = sequential_boundary(basis, cfg.secl.tau_low, cfg.secl.tau_high, sel.delta, sel.alpha,
                                       {s.name: s.episodes for s in settings})
    else:
        boundary = select_boundary(before, cfg.secl.tau_low, cfg.secl.tau_high)
    t["select_boundary"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    before = topped_up(checkpoint, before, boundary)
    t["measure_boundary"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    chosen = [s for s in settings if s.name in boundary]
    stats = client.gather(client.map(workers.collect_setting, [checkpoint] * len(chosen), chosen,
                                     [cfg.collect] * len(chosen), [cfg.rollout] * len(chosen), pure=False))
    rollouts = [r for st in stats for r in st.rollouts]
    path = workers.save_rollouts(rollouts, work / "bare" / "dataset.npz")
    t["collect"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    model, _ = learn.train_online_adapter(checkpoint, workers.load_rollouts(path), cfg.lora, cfg.train,
                                          cfg.secl.beta, progress=None, rows=cfg.collect.rows)
    online = save_adapter_dir(model, "online", work / "bare" / "online")
    t["train_adapter"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    model = learn.load_with_online(checkpoint, online)
    cand, _ = learn.fuse_into_checkpoint(checkpoint, model, cfg.secl.alpha, cfg.secl.rank_cap,
                                         work / "bare" / "candidate", 1, cfg.secl.fusion)
    t["fuse"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    after = topped_up(str(cand), measure(str(cand), settings, [s.episodes for s in settings], 0), boundary)
    t["evaluate"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    verdict.verdict_table(verdict.pair(before, after), {"boundary": boundary}, cfg.verdict.bootstrap)
    t["verdict"] = time.perf_counter() - t0
    return t


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.round")
    ap.add_argument("--profile", default="smoke")
    ap.add_argument("--checkpoint", default=None, help="W_base to start from (default: the committed smoke policy)")
    args = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="secl-bench-round-"))
    os.environ.update(PREFECT_HOME=str(tmp / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(tmp / "storage"),
                      SECL_CACHE=str(tmp / "cache"), SECL_WORK_DIR=str(tmp / "work"),
                      PREFECT_SERVER_ANALYTICS_ENABLED="false", MLFLOW_DISABLE_TELEMETRY="true",
                      PREFECT_TASKS_REFRESH_CACHE="true")  # no cache hits: every stage of the round really runs
    from distributed import Client, LocalCluster
    from mlflow.tracking import MlflowClient
    from prefect.testing.utilities import prefect_test_harness

    from envs.settings import load_grid
    from flows import stages
    from flows.pretrain import pretrain
    from flows.secl import secl
    from sentinel import workers
    from sentinel.config import SMOKE_CHECKPOINT, TrackingConfig, loop_profile, pretrain_profile

    uri = f"sqlite:///{tmp}/mlflow.db"
    MlflowClient(uri, uri).create_experiment("bench", artifact_location=str(tmp / "artifacts"))
    tracking = TrackingConfig(tracking_uri=uri, experiment="bench", model_name="bench-policy")
    # evaluate_online is a diagnostic the bare round does not run: off, so both do the same work
    loop = loop_profile(args.profile).model_copy(update={"tracking": tracking, "evaluate_online": False})
    settings = stages.grid_settings(load_grid(loop.grid), loop.eval_episodes)
    checkpoint = str(Path(args.checkpoint or SMOKE_CHECKPOINT).resolve())

    def cluster():
        # a fresh cluster per round, as each flow run starts its own: env pools start empty
        return LocalCluster(n_workers=loop.runner.n_workers, threads_per_worker=1, processes=True,
                            dashboard_address=None, host="127.0.0.1")

    def warm(dask) -> None:
        # imports and the policy in every worker (not timed in either round); no env pools
        dask.gather([dask.submit(workers.deployed_policy, checkpoint, workers=[w], pure=False)
                     for w in dask.scheduler_info()["workers"]])

    with cluster() as c, Client(c) as dask:
        warm(dask)
        bare = bare_round(dask, loop, checkpoint, settings, tmp)
    bare_s = sum(bare.values())
    with prefect_test_harness(server_startup_timeout=120):
        with cluster() as c, Client(c):  # registers W_base and its round-0 row (not timed)
            pre = pretrain_profile(args.profile).model_copy(update={"tracking": tracking, "checkpoint": checkpoint})
            pre.runner.address = c.scheduler_address
            pretrain(config=pre)
        with cluster() as c, Client(c) as dask:
            warm(dask)
            loop.runner.address = c.scheduler_address
            out = secl(config=loop)["rounds"][0]
    flow_stages = out["seconds"]
    round_s = out["round_seconds"]
    print(f"{'stage':16s} {'bare s':>8s} {'flow s':>8s}")
    for k in ["deploy", "measure", "select_boundary", "measure_boundary", "collect", "train_adapter", "fuse",
              "evaluate", "verdict", "register"]:
        print(f"{k:16s} {bare.get(k, 0.0):8.2f} {flow_stages.get(k, 0.0):8.2f}")
    print(f"{'total':16s} {bare_s:8.2f} {round_s:8.2f}   (flow round status: {out['status']})")
    result = {"round_s": round(round_s, 2), "bare_round_s": round(bare_s, 2),
              "orchestration_fraction": round((round_s - bare_s) / round_s, 3),
              "stages_flow_s": {k: round(v, 2) for k, v in flow_stages.items()},
              "stages_bare_s": {k: round(v, 2) for k, v in bare.items()}, "profile": args.profile}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
