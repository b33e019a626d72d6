"""Flow `pretrain` (deployment `pretrain/offline`): expert demos -> W_base -> round 0 -> registry.

    record_demos (fan-out) -> train_base -> measure (fan-out, round 0 of the matrix) -> register

The registered version gets round 0 and the alias the loop deploys. If the alias already
names a version, the flow does nothing unless `force=True`.
"""
from __future__ import annotations

from pathlib import Path
from typing import Literal

from prefect import flow

from envs.settings import Setting, load_grid
from flows import stages
from flows.runner import dask_address, task_runner
from flows.tasks import record_demos
from reports import forgetting
from sentinel import learn, roundlog, tracking
from sentinel.checkpoint import checkpoint_digest
from sentinel.config import PretrainConfig, pretrain_profile


def demo_settings(cfg: PretrainConfig, settings: list[Setting]) -> list[Setting]:
    if not cfg.demo_settings:
        return settings
    by_name = {s.name: s for s in settings}
    unknown = [n for n in cfg.demo_settings if n not in by_name]
    if unknown:
        raise ValueError(f"demo_settings: {unknown} not in grid '{cfg.grid}' (known: {sorted(by_name)})")
    return [by_name[n] for n in cfg.demo_settings]


def collect_demos(client, run_id: str, cfg: PretrainConfig, sources: list[Setting], root: Path):
    """Expert demos per source setting (fan-out), stored in ManiSkill's format and logged."""
    import numpy as np

    from envs.demos import load_demos

    futures = [record_demos.submit(s, cfg.demos_per_setting, cfg.demo_seed) for s in sources]
    episodes = []
    for s, f in zip(sources, futures):
        out = root / "demos" / s.name
        out.mkdir(parents=True, exist_ok=True)
        payload = f.result()
        (out / "trajectory.h5").write_bytes(payload["h5"])
        (out / "trajectory.json").write_bytes(payload["json"])
        eps = load_demos(out / "trajectory.h5")
        print(f"demos {s.name}: {len(eps)} successful expert trajectories")
        episodes += eps
        client.log_artifacts(run_id, str(out), f"demos/{s.name}")
    digest = tracking.log_dataset(
        client, run_id, {"obs": np.concatenate([e.obs for e in episodes]),
                         "actions": np.concatenate([e.actions for e in episodes])},
        name="expert-demos", source=str((root / "demos").resolve()))
    return episodes, digest


@flow(name="pretrain-stages", log_prints=True)
def pretrain_stages(cfg: PretrainConfig, settings: list[Setting], run_id: str) -> dict:
    client = tracking.connect(cfg.tracking)
    root = Path(cfg.work_dir) / cfg.tracking.model_name / "pretrain"
    if cfg.checkpoint:
        ckpt, digest = Path(cfg.checkpoint).resolve(), "given-checkpoint"
        client.set_tag(run_id, "secl.checkpoint_source", cfg.checkpoint)
        print(f"using the given checkpoint {ckpt} as W_base (no demos, no training)")
    else:
        episodes, digest = collect_demos(client, run_id, cfg, demo_settings(cfg, settings), root)
        instructions = sorted({s.instruction for s in settings})
        ckpt, _ = learn.pretrain_base(episodes, instructions, cfg.policy, cfg.train, root / "checkpoint",
                                      log_fn=roundlog.train_logger(client, run_id, "pretrain"))
    digest_ckpt = checkpoint_digest(ckpt)
    model_uri = tracking.log_policy(run_id, ckpt)

    results = stages.measure(str(ckpt), digest_ckpt, settings, model_uri)
    roundlog.log_results(client, [run_id], results, step=0)
    matrix = forgetting.matrix_from_rows({0: {r.setting: r.sr for r in results}})
    roundlog.log_round_metrics(client, [run_id], matrix, 0)
    tracking.log_matrix(client, run_id, matrix, {})

    tags = tracking.versions_tags(0, digest) | {"matrix_run_id": run_id, "checkpoint_digest": digest_ckpt}
    mv = tracking.register(client, cfg.tracking.model_name, model_uri, f"{cfg.tracking.model_name}:pretrain:"
                           f"{digest_ckpt}", tags, run_id)
    tracking.move_alias(client, cfg.tracking.model_name, cfg.tracking.alias, mv.version)
    return {"version": str(mv.version), "results": [r.model_dump() for r in results]}


@flow(name="pretrain", log_prints=True)
def pretrain(profile: Literal["smoke", "default"] = "default", config: PretrainConfig | None = None,
             force: bool = False) -> dict:
    """Train W_base from expert demos and register it (round 0) unless a deployed version exists."""
    cfg = config or pretrain_profile(profile)
    settings = stages.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    demo_settings(cfg, settings)
    if cfg.checkpoint and not (Path(cfg.checkpoint) / "policy.json").exists():
        raise ValueError(f"checkpoint: no policy checkpoint (policy.json) at '{cfg.checkpoint}'")
    client = tracking.connect(cfg.tracking)
    if tracking.has_alias(client, cfg.tracking) and not force:
        mv = tracking.resolve_alias(client, cfg.tracking)
        print(f"'{cfg.tracking.model_name}@{cfg.tracking.alias}' is v{mv.version}; nothing to do (force=True retrains)")
        return {"version": str(mv.version), "status": "exists"}
    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    run = client.create_run(exp, run_name="pretrain", tags={"secl.kind": "pretrain", "secl.profile": cfg.profile,
                                                            "secl.round": "0"})
    tracking.log_params_flat(client, run.info.run_id, cfg)
    try:
        with dask_address(cfg.runner) as address:
            out = pretrain_stages.with_options(task_runner=task_runner(address))(cfg, settings, run.info.run_id)
    except BaseException as e:
        stages.fail_parent(client, run.info.run_id, e)
        raise
    client.set_tag(run.info.run_id, "secl.registered_version", out["version"])
    client.set_terminated(run.info.run_id, "FINISHED")
    print(f"registered {cfg.tracking.model_name} v{out['version']} as '{cfg.tracking.alias}'")
    return {"status": "trained", **out}
