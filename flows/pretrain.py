"""Flow `pretrain` (deployment `pretrain/offline`): EC-Gen data -> W_base -> round 0 -> registry.

    ecgen_shard (fan-out) -> train_base (L_DCoT) -> measure (fan-out, round 0 of the matrix) -> register

The registered version gets round 0 and the alias the loop deploys. If the lineage already
has a version, the flow does nothing unless `force=True`: pretraining never resets a lineage's
history by accident (an MLflow error while checking is an error, not "absent"). Registration
and the alias move hold the lineage's writer lock (`flows/lock.py`). EC-Gen shards already on disk
(same setting, config and size) are reused, so a crashed run resumes its data generation.
"""
from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Any

from prefect import flow

from envs.ecgen import check_spec
from envs.settings import Setting, load_grid
from envs.thoughts import STATUSES
from flows import lock, recovery, runs
from flows.executor import PrefectExecutor
from flows.runner import dask_address, task_runner
from flows.tasks import bounded, ecgen_shard
from reports import figures
from sentinel import codeversion, forgetting, learn, lineagelog, roundlog, tracking
from sentinel.checkpoint import checkpoint_digest
from sentinel.config import PretrainConfig, ProfileName, pretrain_config
from sentinel.secl import measure
from sentinel.secl.executor import Model, gather


def data_settings(cfg: PretrainConfig) -> list[Setting]:
    grid = load_grid(cfg.data_grid)
    by_name = {s.name: s for s in grid.settings}
    unknown = [n for n in cfg.data_settings if n not in by_name]
    if unknown:
        raise ValueError(f"data_settings: {unknown} not in grid '{cfg.data_grid}' (known: {sorted(by_name)})")
    return [by_name[n] for n in cfg.data_settings] if cfg.data_settings else list(grid.settings)


def generate_data(client, run_id: str, cfg: PretrainConfig, sources: list[Setting], root: Path):
    """EC-Gen shards (fan-out; finished shards on disk are reused), loaded and logged to MLflow."""
    from envs.ecgen_data import completed_shard, load_ecgen, shard_paths, shard_plan, summary

    out = root / "ecgen"
    plan = shard_plan(sources, cfg.episodes_per_setting, cfg.ecgen)
    todo = [(s, k, n) for s, k, n in plan if completed_shard(out, s, k, n, cfg.ecgen) is None]
    print(f"ec-gen: {len(plan)} shards of {cfg.ecgen.episodes_per_shard} attempts, {len(plan) - len(todo)} already "
          f"on disk, {len(todo)} to generate")
    code, _ = codeversion.current()
    shard_task = bounded(ecgen_shard, cfg.timeouts.task_s)
    futures = [(s, k, shard_task.submit(s, k, n, cfg.ecgen, code)) for s, k, n in todo]
    for i, (s, k, f) in enumerate(futures, 1):
        files = gather([f], cfg.timeouts.task_s)[0]
        paths = shard_paths(out, s, k)
        paths["h5"].parent.mkdir(parents=True, exist_ok=True)
        for kind in ("h5", "json", "done"):  # the done marker last: a shard is complete only with it
            paths[kind].write_bytes(files[kind])
        print(f"ec-gen: shard {i}/{len(futures)} done ({s.name} #{k})")
    stats = [completed_shard(out, s, k, n, cfg.ecgen) for s, k, n in plan]
    print(summary(stats))
    episodes = load_ecgen(out)
    if not episodes:
        raise RuntimeError(f"ec-gen: no successful episode in {len(plan)} shards; nothing to train on")
    counts = Counter(int(x) for ep in episodes for x in ep.status)
    total = sum(counts.values())
    kinds = Counter((ep.error or {}).get("type", "clean") for ep in episodes)
    roundlog.log_step_metrics(client, run_id, {
        "ecgen/episodes": len(episodes), "ecgen/transitions": total,
        "ecgen/attempts": sum(st.attempts for st in stats), "ecgen/failed": sum(st.failed for st in stats),
        **{f"ecgen/status_fraction/{STATUSES[k]}": v / total for k, v in counts.items()},
        **{f"ecgen/episodes/{k}": v for k, v in kinds.items()}}, 0)
    client.log_artifacts(run_id, str(out), "ecgen")
    import numpy as np

    digest = tracking.log_dataset(
        client, run_id, {"obs": np.concatenate([e.obs for e in episodes]),
                         "actions": np.concatenate([e.actions for e in episodes]),
                         "status": np.concatenate([e.status for e in episodes]).astype(np.int64),
                         "action_mask": np.concatenate([e.action_mask for e in episodes])},
        name="ec-gen", source=str(out.resolve()))
    return episodes, digest


@flow(name="pretrain-stages", log_prints=True)
def pretrain_stages(cfg: PretrainConfig, settings: list[Setting], run_id: str, force: bool = False) -> dict:
    client = tracking.connect(cfg.tracking)
    root = Path(cfg.work_dir) / cfg.tracking.model_name / "pretrain"
    if cfg.checkpoint:
        ckpt, digest = Path(cfg.checkpoint).resolve(), "given-checkpoint"
        client.set_tag(run_id, "secl.checkpoint_source", cfg.checkpoint)
        print(f"using the given checkpoint {ckpt} as W_base (no data generation, no training)")
    else:
        episodes, digest = generate_data(client, run_id, cfg, data_settings(cfg), root)
        instructions = sorted({s.instruction for s in settings})
        ckpt, _ = learn.pretrain_base(episodes, instructions, cfg.policy, cfg.train, root / "checkpoint",
                                      log_fn=roundlog.train_logger(client, run_id, "pretrain"))
    digest_ckpt = checkpoint_digest(ckpt)
    model_uri = tracking.log_policy(run_id, ckpt)

    results = measure.measure(PrefectExecutor(cfg.timeouts.task_s), Model(str(ckpt), digest_ckpt, model_uri), settings,
                              cfg.timeouts.task_s, cfg.rollout)
    measure.describe(results)
    roundlog.log_results(client, [run_id], results, step=0, model_id=roundlog.model_id(model_uri))
    roundlog.log_thoughts(client, run_id, results, 0, "measure")
    matrix = forgetting.matrix_from_rows({0: {r.setting: r.sr for r in results}})
    roundlog.log_round_metrics(client, [run_id], matrix, 0)
    tracking.log_matrix(client, run_id, matrix, {}, figures.heatmap(matrix))

    tags = tracking.versions_tags(0, digest) | {"matrix_run_id": run_id, "checkpoint_digest": digest_ckpt}
    name = cfg.tracking.model_name
    with lock.writer(name, cfg.timeouts.lock_s):
        if not force and tracking.has_versions(client, name):
            raise tracking.TrackingError(
                f"lineage '{name}' got a version from another writer while this pretraining ran; not registering "
                f"over it (rerun with force=true to replace '{name}@{cfg.tracking.alias}')")
        mv = tracking.register(client, name, model_uri, f"{name}:pretrain:{digest_ckpt}", tags, run_id)
        tracking.move_alias(client, name, cfg.tracking.alias, mv.version)
        lineagelog.record(client, tracking.experiment_id(client, cfg.tracking.experiment), name, "main", matrix, {},
                          0, str(mv.version))
    tracking.describe_model(client, model_uri, cfg, {"round": "0", "variant": "main"})
    return {"version": str(mv.version), "results": [r.model_dump() for r in results]}


@flow(name="pretrain", log_prints=True)
def pretrain(profile: ProfileName = "default", overrides: dict[str, Any] | None = None, force: bool = False) -> dict:
    """Train W_base from EC-Gen data and register it (round 0) unless a deployed version exists: the named
    profile with `overrides` (dotted keys, e.g. {"train.steps": 500}) changed."""
    cfg = pretrain_config(profile, overrides)
    settings = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    if not cfg.checkpoint:
        check_spec(cfg.ecgen, data_settings(cfg))  # bad data settings fail here, before any compute
    if cfg.checkpoint and not (Path(cfg.checkpoint) / "policy.json").exists():
        raise ValueError(f"checkpoint: no policy checkpoint (policy.json) at '{cfg.checkpoint}'")
    client = tracking.connect(cfg.tracking)
    recovery.check_heartbeats()
    recovery.reconcile(client, cfg.tracking.experiment)
    name = cfg.tracking.model_name
    if not force and tracking.has_versions(client, name):
        at = tracking.alias_version(client, name, cfg.tracking.alias)
        where = f"'{name}@{cfg.tracking.alias}' is v{at}" if at else f"lineage '{name}' has versions"
        print(f"{where}; nothing to do (force=true retrains and moves the alias)")
        return {"version": str(at) if at else None, "status": "exists"}
    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    from prefect.runtime import flow_run

    run = client.create_run(exp, run_name="pretrain", tags={
        "secl.kind": "pretrain", "secl.profile": cfg.profile, "secl.round": "0",
        "prefect.flow_run_id": str(flow_run.get_id() or ""), **codeversion.run_tags()})
    tracking.log_params_flat(client, run.info.run_id, cfg)
    try:
        with dask_address(cfg.runner) as address:
            stages_flow = pretrain_stages.with_options(task_runner=task_runner(address),
                                                       timeout_seconds=cfg.timeouts.flow_s)
            out = stages_flow(cfg, settings, run.info.run_id, force)
    except BaseException as e:
        runs.fail_parent(client, run.info.run_id, e)
        raise
    client.set_tag(run.info.run_id, "secl.registered_version", out["version"])
    client.set_terminated(run.info.run_id, "FINISHED")
    print(f"registered {cfg.tracking.model_name} v{out['version']} as '{cfg.tracking.alias}'")
    return {"status": "trained", **out}
