"""Flow `secl` (deployment `loop`): rounds of the Self-Evolving Continual Learning loop.

Each round (a subflow, and a nested MLflow run under the flow run's parent run):

    deploy -> [measure -> select_boundary -> collect (+ the boundary's extra "before" episodes)
           -> train_adapter -> fuse -> evaluate -> verdict] -> register (promote, or reject)

The bracketed part is `sentinel.secl.round.run_round`, the same plain function the benchmarks
call, here with the Prefect executor (flows/executor.py: cached, bounded, retried tasks on the
flow's Dask task runner) and the MLflow logger (flows/mlflow_log.py); deploying, the runs
(flows/runs.py) and registration (flows/registry.py) are the flow's.

The deployed model is whatever the registry alias points at; round numbers and the
round x setting matrix continue from it, so nightly runs pick up where the last one ended.
The verdict compares the candidate with the deployed model on identical held-out starts
(evaluation seeds, which selection and collection never use), paired. The alias moves only
after a round has finished and everything it produced is logged, under the lineage's writer
lock, only if it still names the version the round started from, and only if the promotion
gate passes (a sequential non-inferiority test on the mastered settings,
sentinel/noninferiority.py); a rejected candidate is registered with its reason, and the next
round starts again from the deployed version on new collection seeds (`retries` > 0: the
flow run counts promoted rounds and retries a rejected one up to that many times).

Before any compute: the config and grid are validated, the tracking server must answer, what
an earlier crashed run left in Running is reconciled (`flows/recovery.py`), and a grid that
differs from the lineage's settings is refused (or recorded, `grid_change: record`); settings
the frontier admitted into the deployed version's lineage (`frontier.min_settings`) are part of
its grid, rebuilt from the family tree its round run logged (`frontier/tree.json`). Each
round is bounded by `timeouts.round_s`, each fan-out task by `timeouts.task_s`.
"""
from __future__ import annotations

import json
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from prefect.runtime import flow_run

from envs import frontier, seeds
from envs.settings import Setting, load_grid
from flows import recovery, registry, report, runs
from flows.executor import PrefectExecutor
from flows.mlflow_log import MlflowRoundLog
from flows.runner import dask_address, task_runner
from sentinel import overrides as ov
from sentinel import tracking
from sentinel.config import LoopConfig, ProfileName, loop_config
from sentinel.secl.log import Clock
from sentinel.secl.measure import grid_settings
from sentinel.secl.round import run_round


@flow(name="secl-round", log_prints=True)
def secl_round(cfg: LoopConfig, settings: list[Setting], parent_run_id: str,
               grid_change: dict[str, list[str]] | None = None, tree: list[dict] | None = None) -> dict:
    log = get_run_logger()
    client = tracking.connect(cfg.tracking)
    t_deploy = Clock.now()
    deployed = registry.deploy(client, cfg)
    rnd = runs.open_round(client, cfg, deployed, parent_run_id, started=t_deploy)
    mlog = MlflowRoundLog(client, rnd, deployed, cfg)
    clock = Clock(mlog)
    try:
        clock.record("deploy", Clock.now() - t_deploy)
        if rnd.info["attempt"] >= seeds.ATTEMPTS:  # every collection block of this round is spent
            return runs.end_round(client, rnd, "attempts-exhausted", f"the gate rejected {rnd.info['attempt']} "
                                  f"candidates of v{deployed.version}; a round has {seeds.ATTEMPTS} collection "
                                  "blocks (envs/seeds.py)")
        runs.record_grid_change(client, rnd, grid_change)
        replay_from = tracking.lineage_datasets(client, cfg.tracking.model_name, deployed.version,
                                                runs.work_dir(cfg, "replay")) if cfg.collect.replay else None
        out = run_round(cfg, settings, deployed.model, rnd.round, runs.work_dir(cfg, f"from-v{deployed.version}"),
                        PrefectExecutor(cfg.timeouts.task_s, rnd.run_id, client.tracking_uri), mlog,
                        attempt=rnd.info["attempt"], clock=clock, history=deployed.matrix,
                        boundaries=deployed.boundary_history, held_out_base=not mlog.held_out_measured(),
                        replay_from=replay_from)
        runs.log_grid(client, rnd, cfg, out.settings, [*(tree or []), *rnd.info.get("frontier", [])])
        if out.status != "judged":  # an empty boundary, or nothing collected: nothing to register
            return runs.end_round(client, rnd, out.status, out.reason)
        judgement = out.judgement
        with clock("register"):
            version = registry.register(client, rnd, cfg, deployed, out.candidate, out.dataset, mlog.matrix,
                                        judgement)
        if not judgement.promote:
            log.warning("round %d: candidate v%s rejected (%s); '%s' stays on v%s", rnd.round, version,
                        judgement.reason, cfg.tracking.alias, deployed.version)
            return runs.end_round(client, rnd, "rejected", judgement.reason, version=version)
        log.info("round %d finished: %s v%s is now '%s'", rnd.round, cfg.tracking.model_name, version,
                 cfg.tracking.alias)
        return runs.end_round(client, rnd, "finished", f"registered version {version}", version=version)
    except BaseException as e:
        runs.fail_round(client, rnd, e)
        raise


@flow(name="secl", log_prints=True)
def secl(profile: ProfileName = "default", overrides: dict[str, Any] | None = None) -> dict:
    """Run `rounds` SECL rounds on the deployed policy: the named profile with `overrides` (dotted keys,
    e.g. {"secl.alpha": 0.3, "rounds": 3}) changed; every other field stays the profile's."""
    cfg = loop_config(profile, overrides)                                     # unknown keys, bad values fail here
    settings = grid_settings(load_grid(cfg.grid), cfg.eval_episodes)         # bad YAML fails here
    client = tracking.connect(cfg.tracking)                                   # unreachable server too
    recovery.check_heartbeats()                                               # heartbeats the zombie automation accepts
    recovery.reconcile(client, cfg.tracking.experiment)                       # what a crashed run left behind
    registry.fork_lineage(client, cfg)                                        # an arm's first run: W_base of base_model
    settings, tree = registry.grown(client, cfg, settings)                    # what the frontier admitted so far
    change = registry.check_grid(client, cfg, settings)                       # an alias with no model, another grid
    registry.open_lineage(client, cfg)                                        # the lineage's run: rounds as lines
    parent = runs.open_parent(client, cfg, run_name=f"secl-{flow_run.get_name() or 'local'}")
    client.set_tag(parent, "secl.overrides", json.dumps(ov.flat(overrides, LoopConfig), default=str)[:5000])
    outcomes: list[dict] = []
    try:
        with dask_address(cfg.runner) as address:
            while (stop := runs.next_round(outcomes, cfg.rounds, cfg.retries)) is None:
                one_round = secl_round.with_options(task_runner=task_runner(address),
                                                    timeout_seconds=cfg.timeouts.round_s)
                outcome = one_round(cfg, settings, parent, change, tree)
                outcomes.append(outcome)
                if outcome["status"] == "finished" and outcome.get("frontier"):  # the next round's grid
                    tree = [*tree, *outcome["frontier"]]
                    settings = frontier.replay(settings, outcome["frontier"])
                if outcome["status"] == "rejected":  # the next round starts again from the deployed version
                    print(f"round {outcome['round']} rejected: {outcome['reason']}")
            print(stop)
        summary = report.close_parent(client, cfg, parent, outcomes)
        create_markdown_artifact(summary, key="secl-summary", description="SECL rounds of this flow run")
    except BaseException as e:
        runs.fail_parent(client, parent, e)
        raise
    return {"parent_run_id": parent, "rounds": outcomes}
