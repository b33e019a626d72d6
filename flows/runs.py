"""The MLflow runs of a `secl` flow run: the parent run, one nested run per round, and how each ends.

Both are tagged with their Prefect flow run id (`prefect.flow_run_id`), which is how
reconciliation (flows/recovery.py) finds what a crashed run left in Running.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from mlflow.tracking import MlflowClient

from sentinel import codeversion, tracking
from sentinel.config import LoopConfig
from sentinel.secl.log import Clock


@dataclass
class Round:
    run_id: str
    round: int
    parent_run_id: str
    info: dict = field(default_factory=dict)  # the round's outcome so far (returned by `end_round`)


def work_dir(cfg: LoopConfig, *parts: str) -> Path:
    d = Path(cfg.work_dir).joinpath(cfg.tracking.model_name, *parts)
    d.mkdir(parents=True, exist_ok=True)
    return d


def open_parent(client: MlflowClient, cfg: LoopConfig, run_name: str) -> str:
    from prefect.runtime import flow_run

    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    run = client.create_run(exp, run_name=run_name, tags={
        "secl.kind": "loop", "secl.profile": cfg.profile, "secl.variant": cfg.variant,
        "prefect.flow_run_id": str(flow_run.get_id() or ""),
        "mlflow.note.content": f"SECL loop, profile '{cfg.profile}', {cfg.rounds} round(s) on grid '{cfg.grid}'",
        **codeversion.run_tags()})
    tracking.log_params_flat(client, run.info.run_id, cfg)
    return run.info.run_id


def open_round(client: MlflowClient, cfg: LoopConfig, deployed, parent_run_id: str, started: float) -> Round:
    """The round's MLflow run, tagged with the round subflow's Prefect id (for reconciliation).
    `deployed`: flows.registry.Deployed; `started`: `Clock.now()` when the round began."""
    from prefect.runtime import flow_run

    k = deployed.round + 1
    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    # rounds from this deployed version whose candidate the gate rejected: this attempt collects on new seeds
    attempt = len(client.search_runs([exp], f"tags.`secl.kind` = 'round' and tags.`secl.status` = 'rejected' and "
                                            f"tags.`secl.model_name` = '{cfg.tracking.model_name}' and "
                                            f"tags.`secl.deployed_version` = '{deployed.version}'"))
    run = client.create_run(exp, run_name=f"round-{k}" + (f"-attempt-{attempt + 1}" if attempt else ""), tags={
        "mlflow.parentRunId": parent_run_id, "secl.kind": "round", "secl.round": str(k),
        "secl.attempt": str(attempt), "secl.variant": cfg.variant, "secl.model_name": cfg.tracking.model_name,
        "secl.deployed_version": deployed.version, "secl.deployed_digest": deployed.digest,
        "prefect.flow_run_id": str(flow_run.get_id() or ""), **codeversion.run_tags()})
    tracking.log_params_flat(client, run.info.run_id, cfg)
    client.log_param(run.info.run_id, "round", str(k))  # a chart axis and a group-by key in the MLflow UI
    retry = f" (attempt {attempt + 1}: the gate rejected {attempt} candidate(s) of v{deployed.version})" \
        if attempt else ""
    print(f"round {k}: MLflow run {run.info.run_id}" + retry)
    return Round(run.info.run_id, k, parent_run_id, {"attempt": attempt, "seconds": {}, "started": started})


def gave_up(status: str | None, attempt: int, retries: int) -> bool:
    """A round whose candidate the gate rejected on its last allowed try (`LoopConfig.retries` > 0)."""
    return retries > 0 and status == "rejected" and attempt >= retries


def next_round(outcomes: list[dict], rounds: int, retries: int) -> str | None:
    """Why a flow run stops after `outcomes` (its rounds so far, `end_round`'s dicts), or None to run
    another round (`LoopConfig.rounds` and `retries`)."""
    last = outcomes[-1] if outcomes else None
    if last and last["status"] not in ("finished", "rejected"):
        return f"stopping after round {last['round']}: {last['reason']}"
    if retries == 0:
        return f"{rounds} round(s) run" if len(outcomes) >= rounds else None
    if last and gave_up(last["status"], last.get("attempt", 0), retries):
        return (f"gave up round {last['round']}: the gate rejected {last['attempt'] + 1} candidates "
                f"(retries {retries})")
    promoted = sum(o["status"] == "finished" for o in outcomes)
    return f"{promoted} round(s) promoted" if promoted >= rounds else None


def record_grid_change(client: MlflowClient, rnd: Round, change: dict[str, list[str]] | None) -> None:
    if change:
        client.set_tag(rnd.run_id, "secl.grid_change", json.dumps(change))
        print(f"round {rnd.round}: grid change recorded: added {change['added']}, dropped {change['removed']}")


def log_grid(client: MlflowClient, rnd: Round, cfg: LoopConfig, settings: list, tree: list[dict]) -> None:
    """The round's settings as a grid file (`grid.yaml`) and, where the frontier has grown the
    lineage's grid, its family tree (`frontier/tree.json`, what the next flow run rebuilds the
    grid from): logged before anything is registered, so a registered version's run always has them."""
    from envs.frontier import grid_yaml
    from envs.settings import SettingsGrid

    client.log_text(rnd.run_id, grid_yaml(SettingsGrid(name=cfg.grid, settings=settings)), "grid.yaml")
    if tree:
        client.log_dict(rnd.run_id, {"admitted": tree}, tracking.FRONTIER_JSON)


def end_round(client: MlflowClient, rnd: Round, status: str, reason: str, version: str | None = None) -> dict:
    client.set_tag(rnd.run_id, "secl.status", status)
    client.set_tag(rnd.run_id, "secl.reason", reason)
    client.set_terminated(rnd.run_id, "FINISHED")
    print(f"round {rnd.round}: {status} ({reason})")
    info = {k: v for k, v in rnd.info.items() if k != "started"}
    if "started" in rnd.info:
        info["round_seconds"] = Clock.now() - rnd.info["started"]
    return {"round": rnd.round, "status": status, "reason": reason, "version": version,
            "run_id": rnd.run_id, **info}


def _mark_failed(client: MlflowClient, run_id: str, error: BaseException) -> None:
    """Best effort: the original error is what the caller re-raises, even if MLflow is down too
    (the next run's reconciliation then marks the run FAILED)."""
    try:
        client.set_tag(run_id, "secl.status", "failed")
        client.set_tag(run_id, "secl.error", f"{type(error).__name__}: {error}"[:4000])
        client.set_terminated(run_id, "FAILED")
    except Exception as e:  # noqa: BLE001
        print(f"could not mark MLflow run {run_id} FAILED ({e}); the next flow run will reconcile it")


def fail_round(client: MlflowClient, rnd: Round, error: BaseException) -> None:
    _mark_failed(client, rnd.run_id, error)


def fail_parent(client: MlflowClient, parent_run_id: str, error: BaseException) -> None:
    _mark_failed(client, parent_run_id, error)
