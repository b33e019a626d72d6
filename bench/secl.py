"""Arms x rounds of the SECL loop through the real flows, judged paired on held-out seeds.

    python -m bench.secl [--arms default] [--rounds 3] [--checkpoint tests/data/smoke_policy]
                         [--profile default] [--work DIR] [--workers 2]

Each arm is its own lineage (`variant`, `tracking.base_model`), forked from one W_base
registered once (the pretrain flow with `--checkpoint`), in a Prefect test server and an MLflow
SQLite store under `--work` (default: a new temporary directory; pass the same one to resume:
an arm's finished rounds are not run again, and a model already judged by the final
evaluation is not simulated again: `--work/final/`). Arms:

- `default`: the profile as it is (own successes plus failures relabelled with the goal they
  reached, `collect.hindsight`);
- `successes_only`: the same without relabelled failures (the default profile before
  2026-12-15's hindsight run);
- `plain_lora`: the same with beta = 0 (no orthogonality penalty);
- `paper`: the `paper` profile (every success, adapters on every layer, alpha 0.9);
- `control`: the positive control, `collect.strategy: expert` (EC-Gen episodes);
- `advantage`: the profile with `collect.strategy: advantage` (failures kept with per-start
  advantages, FPO's clipped objective);
- `none`: no SECL; the final evaluation of W_base against itself (the A/A floor).

After the rounds, W_base and each arm's deployed version run the same held-out seeds: the round-0
boundary settings (chosen by the first arm's round 1) with `verdict.boundary_episodes` episodes,
the settings W_base had mastered (held-out SR >= 0.8) with the grid's count. Prints a table and,
last, one JSON object: `boundary_gain`, `boundary_gain_ci_low`, `mastered_drop` (positive =
worse) of the first arm, `control_gain` (when run), `arms` (all of them), `rounds`, `minutes`.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path

ARMS = ("default", "successes_only", "plain_lora", "paper", "control", "advantage", "none")


def arm_config(arm: str, profile: str, tracking, rounds: int):
    from sentinel.config import loop_profile

    cfg = loop_profile("paper" if arm == "paper" else profile)
    if arm == "paper" and profile == "smoke":  # the paper's values on the smoke grid
        cfg = loop_profile("smoke").model_copy(update={"secl": cfg.secl, "collect": cfg.collect.model_copy(
            update={"starts": 8, "budget": 8}), "lora": cfg.lora})
    t = tracking.model_copy(update={"model_name": f"bench-{arm}", "base_model": tracking.model_name})
    cfg = cfg.model_copy(update={"variant": arm, "tracking": t, "rounds": rounds})
    if arm == "plain_lora":
        cfg.secl = cfg.secl.model_copy(update={"beta": 0.0})
    if arm in ("successes_only", "control", "advantage"):  # these learn from no relabelled failure
        cfg.collect = cfg.collect.model_copy(update={"hindsight": 0})
    if arm == "control":
        cfg.collect = cfg.collect.model_copy(update={"strategy": "expert"})
    if arm == "advantage":
        cfg.collect = cfg.collect.model_copy(update={"strategy": "advantage"})
    return cfg


def rounds_done(client, experiment: str, variant: str) -> int:
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], f"tags.`secl.kind` = 'round' and tags.`secl.variant` = '{variant}'")
    return sum(r.data.tags.get("secl.status") in ("finished", "rejected") for r in runs)


def first_boundary(client, experiment: str, variant: str) -> list[str]:
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], f"tags.`secl.kind` = 'round' and tags.`secl.variant` = '{variant}'",
                              order_by=["start_time ASC"], max_results=1)
    tag = runs[0].data.tags.get("secl.boundary", "(empty)") if runs else "(empty)"
    return [] if tag == "(empty)" else tag.split(",")


def final_measure(pool, ckpt: str, settings, budget: dict[str, int], rollout, work: Path, repeat: int = 0) -> list:
    """The final held-out evaluation of one checkpoint, cached in `work/final/` by checkpoint digest,
    episode budget, rollout config and code version, so a resumed ablation (more arms, or the same
    arms again) does not simulate a model it has already judged. `repeat` > 0 is another run of the
    same model (the A/A arm), never served from the first one's cache."""
    import hashlib
    import pickle

    from bench.strategies import measure_all
    from sentinel import codeversion
    from sentinel.checkpoint import checkpoint_digest

    key = hashlib.sha256(json.dumps([checkpoint_digest(ckpt), sorted(budget.items()), rollout.model_dump(mode="json"),
                                     codeversion.current()[0], repeat]).encode()).hexdigest()[:16]
    path = work / "final" / f"{key}.pkl"
    if path.exists():
        print(f"final evaluation of {ckpt}: cached ({path.name})", flush=True)
        return pickle.loads(path.read_bytes())
    results = measure_all(pool, ckpt, settings, budget, 0, rollout)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.with_suffix(".tmp").write_bytes(pickle.dumps(results))
    path.with_suffix(".tmp").replace(path)
    return results


def log_ablation(client, experiment: str, arms: list[str], boundary: list[str], mastered: float, final: dict,
                 args) -> "pd.DataFrame":
    """An `ablation` run in the experiment: Table 4 (rounds x arms against W_base, paired;
    reports/table4.py) as the MLflow table `ablation/table4.json`, the final evaluation per arm as
    `ablation/final.json` and metrics `<arm>/boundary_gain`, `<arm>/mastered_drop`."""
    import pandas as pd

    from reports import gather, table4
    from sentinel import codeversion, roundlog

    names = {f"bench-{a}" for a in arms}
    lineages = [lin for lin in gather.gather(client, experiment, videos=False).lineages if lin.model_name in names]
    t4 = table4.against_round0(lineages, boundary0=boundary, mastered=mastered)
    exp = client.get_experiment_by_name(experiment).experiment_id
    run = client.create_run(exp, run_name=f"ablation-{'-'.join(arms)}-{args.rounds}r", tags={
        "secl.kind": "ablation", "mlflow.note.content": f"bench.secl: arms {arms}, {args.rounds} round(s) from "
        f"{args.checkpoint}; Table 4 in ablation/table4.json", **codeversion.run_tags()})
    rid = run.info.run_id
    for k, v in {"arms": ",".join(arms), "rounds": args.rounds, "checkpoint": args.checkpoint,
                 "boundary0": ",".join(boundary)}.items():
        client.log_param(rid, k, str(v))
    client.log_table(rid, data=t4, artifact_file="ablation/table4.json")
    final_rows = [{"arm": a, **{k: (v if not isinstance(v, list) else str(v)) for k, v in r.items()}}
                  for a, r in final.items()]
    client.log_table(rid, data=pd.DataFrame(final_rows), artifact_file="ablation/final.json")
    roundlog.log_step_metrics(client, rid, {f"{a}/{k}": r[k] for a, r in final.items()
                                            for k in ("boundary_gain", "mastered_drop", "minutes")
                                            if r.get(k) is not None}, args.rounds)
    client.set_terminated(rid, "FINISHED")
    return t4


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.secl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--arms", default="default", help=f"comma-separated, of {', '.join(ARMS)}")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--checkpoint", default="tests/data/smoke_policy", help="W_base")
    ap.add_argument("--profile", default="default", choices=["default", "smoke"])
    ap.add_argument("--work", default=None, help="state directory (reuse it to resume)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    arms = args.arms.split(",")
    if bad := [a for a in arms if a not in ARMS]:
        ap.error(f"--arms: unknown {bad} (known: {', '.join(ARMS)})")
    if args.rounds < 1:
        ap.error(f"--rounds must be >= 1, got {args.rounds}")
    work = Path(args.work or tempfile.mkdtemp(prefix="secl-bench-secl-")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    os.environ.update(PREFECT_HOME=str(work / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(work / "storage"),
                      SECL_CACHE=str(work / "cache"), SECL_WORK_DIR=str(work / "work"),
                      PREFECT_SERVER_ANALYTICS_ENABLED="false", MLFLOW_DISABLE_TELEMETRY="true")
    from mlflow.tracking import MlflowClient
    from prefect.testing.utilities import prefect_test_harness

    from envs.settings import load_grid
    from flows import stages
    from flows.pretrain import pretrain
    from flows.secl import secl
    from sentinel import tracking, verdict
    from sentinel.config import TrackingConfig, loop_profile, pretrain_profile

    t0 = time.perf_counter()
    uri = f"sqlite:///{work}/mlflow.db"
    client = MlflowClient(uri, uri)
    if client.get_experiment_by_name("bench-secl") is None:
        client.create_experiment("bench-secl", artifact_location=str(work / "artifacts"))
    base = TrackingConfig(tracking_uri=uri, experiment="bench-secl", model_name="bench-base")
    minutes: dict[str, float] = {}
    with prefect_test_harness(server_startup_timeout=120):
        pre = pretrain_profile(args.profile).model_copy(update={"tracking": base, "checkpoint": args.checkpoint})
        pretrain(config=pre)
        for arm in arms:
            if arm == "none":
                continue
            cfg = arm_config(arm, args.profile, base, args.rounds)
            left = args.rounds - rounds_done(client, base.experiment, arm)
            t_arm = time.perf_counter()
            if left > 0:
                secl(config=cfg.model_copy(update={"rounds": left}))
            minutes[arm] = round((time.perf_counter() - t_arm) / 60, 1)
            print(f"arm {arm}: {args.rounds} round(s) done ({minutes[arm]} min this run)", flush=True)

    loop = loop_profile(args.profile)
    settings = stages.grid_settings(load_grid(loop.grid), loop.eval_episodes)
    ref = next((a for a in arms if a != "none"), None)
    boundary = first_boundary(client, base.experiment, ref) if ref else []
    w_base = client.get_model_version_by_alias(base.model_name, "deployed")
    ckpts = {"W_base": str(tracking.download_checkpoint(client, w_base))}
    for arm in arms:
        if arm != "none":
            mv = client.get_model_version_by_alias(f"bench-{arm}", "deployed")
            ckpts[arm] = str(tracking.download_checkpoint(client, mv))
    budget = {s.name: max(loop.verdict.boundary_episodes, s.episodes) if s.name in boundary else s.episodes
              for s in settings}
    results: dict[str, list] = {}
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        for name, ck in ckpts.items():
            results[name] = final_measure(pool, ck, settings, budget, loop.rollout, work)
        if "none" in arms:
            results["none"] = final_measure(pool, ckpts["W_base"], settings, budget, loop.rollout, work, repeat=1)
    mastered = [r.setting for r in results["W_base"] if r.sr >= loop.gate.mastered and r.setting not in boundary]
    table = {}
    for arm in arms:
        t = verdict.verdict_table(verdict.pair(results["W_base"], results[arm]),
                                  {"boundary": boundary, "mastered": mastered})
        pooled = {r["scope"]: r for r in t[t.pooled].to_dict("records")}
        b, m = pooled.get("boundary"), pooled.get("mastered")
        table[arm] = {"boundary_gain": b and b["diff"], "boundary_ci": b and [b["ci_low"], b["ci_high"]],
                      "boundary_p": b and b["p_value"], "boundary_pairs": b and b["n"],
                      "mastered_drop": m and -m["diff"], "mastered_diff_ci": m and [m["ci_low"], m["ci_high"]],
                      "mastered_pairs": m and m["n"], "minutes": minutes.get(arm, 0.0)}
    print(f"round-0 boundary: {boundary}; mastered: {mastered}")
    print(f"{'arm':12s} {'boundary gain':>14s} {'95% CI':>18s} {'mastered drop':>14s} {'minutes':>8s}")
    for arm, r in table.items():
        ci = r["boundary_ci"] or [float("nan")] * 2
        print(f"{arm:12s} {r['boundary_gain'] or 0:+14.3f} [{ci[0]:+.3f}, {ci[1]:+.3f}] "
              f"{r['mastered_drop'] or 0:+14.3f} {r['minutes']:8.1f}")
    table4 = log_ablation(client, base.experiment, arms, boundary, loop.gate.mastered, table, args)
    print("Table 4 (each deployed round against W_base, paired, from the logged per-episode outcomes):")
    print(table4[["variant", "round", "scope", "n", "sr_round0", "sr", "diff", "ci_low", "ci_high", "p_value"]]
          .round(3).to_string(index=False))
    main_arm = table[arms[0]]
    out = {"boundary_gain": main_arm["boundary_gain"],
           "boundary_gain_ci_low": main_arm["boundary_ci"] and main_arm["boundary_ci"][0],
           "mastered_drop": main_arm["mastered_drop"],
           "control_gain": table["control"]["boundary_gain"] if "control" in table else None,
           "arms": table, "boundary": boundary, "mastered": mastered, "rounds": args.rounds,
           "minutes": round((time.perf_counter() - t0) / 60, 1), "work": str(work)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
