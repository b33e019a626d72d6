"""Flow `secl` (deployment `loop`): rounds of the Self-Evolving Continual Learning loop.

Each round (a subflow, and a nested MLflow run under the flow run's parent run):

    deploy -> measure -> select_boundary -> collect (+ the boundary's extra "before" episodes)
           -> train_adapter -> fuse -> evaluate -> verdict -> register (promote, or reject)

The deployed model is whatever the registry alias points at; round numbers and the
round x setting matrix continue from it, so nightly runs pick up where the last one ended.
The verdict compares the candidate with the deployed model on identical held-out starts
(evaluation seeds, which selection and collection never use), paired. The alias moves only
after a round has finished and everything it produced is logged, under the lineage's writer
lock, only if it still names the version the round started from, and only if the promotion
gate passes (`gate.max_drop` on the mastered settings); a rejected candidate is registered
with its reason, and the next round starts again from the deployed version on new
collection seeds.

Before any compute: the config and grid are validated, the tracking server must answer, what
an earlier crashed run left in Running is reconciled (`flows/recovery.py`), and a grid that
differs from the lineage's settings is refused (or recorded, `grid_change: record`). Each
round is bounded by `timeouts.round_s`, each fan-out task by `timeouts.task_s`.
"""
from __future__ import annotations

import json
from typing import Any

from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact
from prefect.runtime import flow_run

from envs.settings import Setting, load_grid
from flows import recovery, stages
from flows.runner import dask_address, task_runner
from sentinel import tracking
from sentinel import overrides as ov
from sentinel.config import LoopConfig, ProfileName, loop_config


@flow(name="secl-round", log_prints=True)
def secl_round(cfg: LoopConfig, settings: list[Setting], parent_run_id: str,
               grid_change: dict[str, list[str]] | None = None) -> dict:
    log = get_run_logger()
    client = tracking.connect(cfg.tracking)
    t_deploy = stages.Clock.now()
    deployed = stages.deploy(client, cfg)
    rnd = stages.open_round(client, cfg, deployed, parent_run_id)
    clock = stages.Clock(client, rnd, start=t_deploy)
    try:
        clock.record("deploy", stages.Clock.now() - t_deploy)
        stages.record_grid_change(client, rnd, grid_change)
        with clock("measure"):
            before = stages.measure(deployed.checkpoint, deployed.digest, settings, deployed.artifact_uri,
                                    cfg.timeouts.task_s, cfg.rollout)
            stages.log_measure(client, rnd, before)
        with clock("select_boundary"):
            if cfg.selection.rule == "fixed":
                boundary = stages.select_boundary(client, rnd, before, cfg.secl)
            else:
                basis = stages.measure_for_selection(client, rnd, deployed, settings, cfg)
                boundary = stages.select_boundary(client, rnd, basis, cfg.secl, cfg.selection, settings)
        if not boundary:
            return stages.end_round(client, rnd, "empty-boundary",
                                    f"no setting has {cfg.secl.tau_low} <= SR <= {cfg.secl.tau_high}; nothing to learn")
        chosen = [s for s in settings if s.name in boundary]
        with clock("collect"):  # beside it, the verdict's extra "before" episodes: boundary settings get more
            pending = stages.submit_collect(client, rnd, deployed, chosen, cfg)
            topup = stages.submit_measures(deployed.checkpoint, deployed.digest, stages.extension_jobs(
                {r.setting: r.episodes for r in before}, settings, boundary, cfg.verdict.boundary_episodes),
                deployed.artifact_uri, cfg.timeouts.task_s, cfg.rollout)
            dataset = stages.finish_collect(client, rnd, deployed, cfg, pending)
            before = stages.merge_extensions(before, stages.wait(topup, cfg.timeouts.task_s))
        if dataset.episodes == 0:
            return stages.end_round(client, rnd, "no-successes", "collection kept no successful rollout")
        with clock("train_adapter"):
            online_dir = stages.train_adapter(client, rnd, deployed, dataset, cfg)
        online = None
        if cfg.evaluate_online:
            with clock("evaluate_online"):
                online = stages.evaluate_online(client, rnd, deployed, online_dir, chosen, cfg.timeouts.task_s,
                                                cfg.rollout)
        with clock("fuse"):
            candidate = stages.fuse(client, rnd, deployed, online_dir, cfg)
        with clock("evaluate"):  # the videos' tasks first, so they run beside the evaluation, not after it
            videos = stages.submit_videos(client, rnd, deployed, candidate, chosen, cfg) if cfg.videos else None
            after = stages.evaluate(candidate.checkpoint, candidate.digest, candidate.artifact_uri, settings,
                                    boundary, cfg.verdict.boundary_episodes, cfg.timeouts.task_s, cfg.rollout)
            matrix = stages.log_evaluation(client, rnd, deployed, before, after, boundary, online,
                                           candidate.artifact_uri)
        if videos is not None:
            with clock("videos"):  # what is left of them once the evaluation is in
                stages.log_videos(client, rnd, deployed, chosen, videos, cfg)
        with clock("verdict"):
            judgement = stages.judge(client, rnd, cfg, deployed, before, after, boundary, candidate.artifact_uri)
        with clock("register"):
            version = stages.register(client, rnd, cfg, deployed, candidate, dataset, matrix, judgement)
        if not judgement.promote:
            log.warning("round %d: candidate v%s rejected (%s); '%s' stays on v%s", rnd.round, version,
                        judgement.reason, cfg.tracking.alias, deployed.version)
            return stages.end_round(client, rnd, "rejected", judgement.reason, version=version)
        log.info("round %d finished: %s v%s is now '%s'", rnd.round, cfg.tracking.model_name, version,
                 cfg.tracking.alias)
        return stages.end_round(client, rnd, "finished", f"registered version {version}", version=version)
    except BaseException as e:
        stages.fail_round(client, rnd, e)
        raise


@flow(name="secl", log_prints=True)
def secl(profile: ProfileName = "default", overrides: dict[str, Any] | None = None) -> dict:
    """Run `rounds` SECL rounds on the deployed policy: the named profile with `overrides` (dotted keys,
    e.g. {"secl.alpha": 0.3, "rounds": 3}) changed; every other field stays the profile's."""
    cfg = loop_config(profile, overrides)                                     # unknown keys, bad values fail here
    settings = stages.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)  # bad YAML fails here
    client = tracking.connect(cfg.tracking)                                   # unreachable server too
    recovery.check_heartbeats()                                               # heartbeats the zombie automation accepts
    recovery.reconcile(client, cfg.tracking.experiment)                       # what a crashed run left behind
    stages.fork_lineage(client, cfg)                                          # an arm's first run: W_base of base_model
    change = stages.check_grid(client, cfg, settings)                         # an alias with no model, another grid
    stages.open_lineage(client, cfg)                                          # the lineage's run: rounds as lines
    parent = stages.open_parent(client, cfg, run_name=f"secl-{flow_run.get_name() or 'local'}")
    client.set_tag(parent, "secl.overrides", json.dumps(ov.flat(overrides, LoopConfig), default=str)[:5000])
    outcomes: list[dict] = []
    try:
        with dask_address(cfg.runner) as address:
            for i in range(cfg.rounds):
                run_round = secl_round.with_options(task_runner=task_runner(address),
                                                    timeout_seconds=cfg.timeouts.round_s)
                outcome = run_round(cfg, settings, parent, change)
                outcomes.append(outcome)
                if outcome["status"] == "rejected":  # the next round starts again from the deployed version
                    print(f"round {outcome['round']} rejected: {outcome['reason']}")
                elif outcome["status"] != "finished":
                    print(f"stopping after round {outcome['round']}: {outcome['reason']}")
                    break
        summary = stages.close_parent(client, cfg, parent, outcomes)
        create_markdown_artifact(summary, key="secl-summary", description="SECL rounds of this flow run")
    except BaseException as e:
        stages.fail_parent(client, parent, e)
        raise
    return {"parent_run_id": parent, "rounds": outcomes}
