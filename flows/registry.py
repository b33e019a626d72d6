"""The registry side of the loop: what is deployed, a lineage's start, and a round's registration.

Every write to a lineage's versions and alias holds its writer lock (flows/lock.py).
"""
from __future__ import annotations

from dataclasses import dataclass

import pandas as pd
from mlflow.tracking import MlflowClient

from envs.settings import Setting
from flows import lock
from flows.runs import Round
from reports import figures
from sentinel import forgetting, lineagelog, tracking
from sentinel.checkpoint import checkpoint_digest
from sentinel.config import LoopConfig
from sentinel.secl.adapt import Candidate
from sentinel.secl.collect import Dataset
from sentinel.secl.executor import Model
from sentinel.secl.gate import Judgement


@dataclass
class Deployed:
    version: str
    round: int                 # the round that produced this version (0 = pretrained base)
    checkpoint: str
    digest: str
    artifact_uri: str
    matrix: pd.DataFrame
    boundary_history: dict[int, list[str]]

    @property
    def model(self) -> Model:
        return Model(self.checkpoint, self.digest, self.artifact_uri)


def deploy(client: MlflowClient, cfg: LoopConfig) -> Deployed:
    """The version the alias points at, on local disk, with the matrix it continues."""
    mv = tracking.resolve_alias(client, cfg.tracking)
    ckpt = tracking.download_checkpoint(client, mv)
    matrix, history = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    print(f"deploy: {mv.name} v{mv.version} (round {mv.tags.get('round', '0')}) from {ckpt}")
    return Deployed(mv.version, int(mv.tags.get("round", "0")), str(ckpt), checkpoint_digest(ckpt),
                    f"models:/{mv.name}/{mv.version}", matrix, history)


def grown(client: MlflowClient, cfg: LoopConfig, settings: list[Setting]) -> tuple[list[Setting], list[dict]]:
    """The grid's settings and those the frontier admitted into the deployed version's lineage
    (rebuilt from its family tree, `envs.frontier.replay`), with that tree."""
    from envs import frontier

    mv = tracking.resolve_alias(client, cfg.tracking)
    tree = tracking.load_frontier(client, mv.tags["matrix_run_id"])
    if not tree:
        return settings, []
    grown_ = frontier.replay(settings, tree)  # a child keeps its parent's episodes and step limit
    print(f"frontier: lineage '{cfg.tracking.model_name}' v{mv.version} has grown the grid by "
          f"{len(grown_) - len(settings)} setting(s)")
    return grown_, tree


def fork_lineage(client: MlflowClient, cfg: LoopConfig) -> str | None:
    """A lineage with no deployed version and a `tracking.base_model` starts from that model's
    round-0 version: the same logged model registered as its v1 (tags, matrix run and all), under
    the new lineage's writer lock. Returns the new version, or None when nothing was forked."""
    t = cfg.tracking
    if t.base_model is None or tracking.has_alias(client, t):
        return None
    src = tracking.round0_version(client, t.base_model)
    if src is None:
        raise tracking.TrackingError(f"tracking.base_model: '{t.base_model}' has no round-0 version to start lineage "
                                     f"'{t.model_name}' from (run the pretrain flow first)")
    tags = {k: v for k, v in src.tags.items() if k != "secl.key"} | {
        "forked_from": f"{t.base_model}/v{src.version}", "secl.variant": cfg.variant}
    with lock.writer(t.model_name, cfg.timeouts.lock_s):
        mv = tracking.register(client, t.model_name, src.source, f"{t.model_name}:fork:{t.base_model}:v{src.version}",
                               tags, src.run_id)
        tracking.move_alias(client, t.model_name, t.alias, mv.version)
        matrix, history = tracking.load_matrix(client, src.tags["matrix_run_id"])
        lineagelog.ensure(client, tracking.experiment_id(client, t.experiment), t.model_name, cfg.variant, matrix,
                          history, {0: str(mv.version)})
    print(f"lineage '{t.model_name}' (variant '{cfg.variant}') starts from {t.base_model} v{src.version}: "
          f"v{mv.version}")
    return str(mv.version)


def check_grid(client: MlflowClient, cfg: LoopConfig, settings: list[Setting]) -> dict[str, list[str]]:
    """How the grid's settings differ from the deployed lineage's matrix; refused unless
    `grid_change: record` (raised before any compute)."""
    mv = tracking.resolve_alias(client, cfg.tracking)
    matrix, _ = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    change = forgetting.grid_change(matrix, [s.name for s in settings])
    if (change["added"] or change["removed"]) and cfg.grid_change == "refuse":
        raise ValueError(
            f"grid: '{cfg.grid}' does not match the settings of lineage '{cfg.tracking.model_name}' "
            f"(v{mv.version}): it adds {change['added'] or 'none'} and drops {change['removed'] or 'none'}. "
            f"Run it as its own lineage (override tracking.model_name), or override grid_change=record "
            f"to record a grid change in this lineage (`-p overrides='{{\"grid_change\": \"record\"}}'`).")
    return change if (change["added"] or change["removed"]) else {}


def open_lineage(client: MlflowClient, cfg: LoopConfig) -> str:
    """The lineage's long-lived run (`sentinel/lineagelog.py`), backfilled from the deployed matrix
    the first time (a store from before lineage runs existed gets one too)."""
    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    found = lineagelog.find(client, exp, cfg.tracking.model_name)
    if found is not None:
        return found
    with lock.writer(cfg.tracking.model_name, cfg.timeouts.lock_s):
        mv = tracking.resolve_alias(client, cfg.tracking)
        matrix, history = tracking.load_matrix(client, mv.tags["matrix_run_id"])
        rid, _ = lineagelog.ensure(client, exp, cfg.tracking.model_name, cfg.variant, matrix, history,
                                   {int(mv.tags.get("round", "0")): str(mv.version)})
    return rid


def register(client: MlflowClient, rnd: Round, cfg: LoopConfig, deployed: Deployed, candidate: Candidate,
             dataset: Dataset, matrix: pd.DataFrame, judgement: Judgement | None = None) -> str:
    """Register the candidate; move the alias to it unless the gate rejected it (then the version
    is tagged `secl.rejected` with the reason, and the alias stays on the deployed version)."""
    history = {**deployed.boundary_history, rnd.round: rnd.info.get("boundary", [])}
    tracking.log_matrix(client, rnd.run_id, matrix, history, figures.heatmap(matrix))
    tags = tracking.versions_tags(rnd.round, dataset.digest) | {
        "matrix_run_id": rnd.run_id, "parent_version": deployed.version, "checkpoint_digest": candidate.digest,
        "secl.variant": cfg.variant}
    promote = judgement is None or judgement.promote
    if not promote:
        tags |= {"secl.rejected": "true", "secl.rejected_reason": judgement.reason}
    key = f"{cfg.tracking.model_name}:v{deployed.version}:round-{rnd.round}:{candidate.digest}"
    name, alias = cfg.tracking.model_name, cfg.tracking.alias
    with lock.writer(name, cfg.timeouts.lock_s):
        now = tracking.alias_version(client, name, alias)
        if str(now) != str(deployed.version):
            raise tracking.TrackingError(
                f"'{name}@{alias}' moved from v{deployed.version} to v{now} while round {rnd.round} ran (another "
                f"writer: pretrain/offline with force=true, or a second loop); this round's candidate was not "
                f"registered. Rerun secl/loop to start a round from v{now}.")
        mv = tracking.register(client, name, candidate.artifact_uri, key, tags, rnd.run_id)
        if promote:
            tracking.move_alias(client, name, alias, mv.version)
            lineagelog.record(client, tracking.experiment_id(client, cfg.tracking.experiment), name, cfg.variant,
                              matrix, history, rnd.round, str(mv.version))
    tracking.describe_model(client, candidate.artifact_uri, cfg, {"round": str(rnd.round), "variant": cfg.variant,
                            "parent_version": deployed.version, "dataset_digest": dataset.digest})
    client.set_tag(rnd.run_id, "secl.registered_version", mv.version)
    if not promote:
        client.set_tag(rnd.run_id, "secl.rejected_version", mv.version)
    return str(mv.version)
