"""Everything a report needs, read back from the tracking server (runs, versions, artifacts).

A lineage is one registered model (one `variant`); its history is the matrix of the version the
alias points at, its intervals come from the runs that measured each deployed round, and its
rounds (finished, rejected, failed, empty boundary) are the `secl.kind = round` runs tagged with
its model name.
"""
from __future__ import annotations

import json
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
from mlflow.tracking import MlflowClient

from sentinel import lineagelog, tracking


@dataclass
class RoundRun:
    run_id: str
    name: str
    round: int
    attempt: int
    status: str                   # finished | rejected | failed | empty-boundary | no-successes | running
    reason: str
    boundary: list[str]
    verdict: pd.DataFrame | None   # evaluation/verdict.json
    before_after: pd.DataFrame | None  # evaluation/before_after.json
    episodes: pd.DataFrame | None = None  # evaluation/episodes.json: model, setting, seed, success, ...
    videos: dict[str, bytes] = field(default_factory=dict)  # artifact path -> mp4 bytes
    seconds: dict[str, float] = field(default_factory=dict)


@dataclass
class Lineage:
    model_name: str
    variant: str
    version: str | None
    matrix: pd.DataFrame
    history: dict[int, list[str]]
    ci: dict[int, dict[str, tuple[float, float, float]]]  # round -> setting -> (low, high, episodes)
    rounds: list[RoundRun]
    lineage_run_id: str | None = None
    tree: list[dict] = field(default_factory=list)  # the frontier's admissions (`frontier/tree.json`), oldest first
    held_out: dict[int, pd.DataFrame] = field(default_factory=dict)  # model round -> its held-out episodes
    confirmed: pd.DataFrame | None = None  # the newest `bench.forgetting` run's forgetting/confirm.json


@dataclass
class FinalTable:
    """An ablation run's final evaluation (`ablation/final.json`) and the seed block it read."""

    run_id: str
    name: str
    block: str  # dev | confirm | test (the sealed block, `envs/seeds.py`)
    table: pd.DataFrame


@dataclass
class Report:
    experiment: str
    experiment_id: str
    tracking_uri: str
    lineages: list[Lineage]
    finals: list[FinalTable] = field(default_factory=list)


def _metric(metrics: dict[str, float], name: str, setting: str) -> float | None:
    for key in (f"{name}/{setting}", f"{name}.{setting}"):  # runs from before the '/' names too
        if key in metrics:
            return metrics[key]
    return None


def held_out_change(base: pd.DataFrame, later: pd.DataFrame):
    """The held-out settings' pooled change from `base` to `later` (both `held_out/episodes_<k>.json`
    tables), paired on the same settings and seeds (`verdict.compare`)."""
    from sentinel import verdict

    pairs = base.merge(later, on=["setting", "seed"], suffixes=("_0", "_k"))
    return verdict.compare(pd.DataFrame({"setting": pairs["setting"], "before": pairs["success_0"].astype(int),
                                         "after": pairs["success_k"].astype(int)}), "held_out", boot=2000)


def read_table(client: MlflowClient, run_id: str, path: str, tmp: str) -> pd.DataFrame | None:
    try:
        local = client.download_artifacts(run_id, path, tmp)
    except Exception:  # noqa: BLE001  (absent: a failed round, an empty boundary)
        return None
    payload = json.loads(Path(local).read_text())
    return pd.DataFrame(payload["data"], columns=payload["columns"])


def _videos(client: MlflowClient, run_id: str, tmp: str) -> dict[str, bytes]:
    try:
        files = client.list_artifacts(run_id, "videos")
    except Exception:  # noqa: BLE001
        return {}
    out = {}
    for f in files:
        if f.path.endswith(".mp4"):
            out[f.path] = Path(client.download_artifacts(run_id, f.path, tmp)).read_bytes()
    return out


def lineage_names(client: MlflowClient, experiment_id: str) -> list[tuple[str, str]]:
    """(model name, variant) of every lineage with a run in the experiment, main lineage first."""
    found: dict[str, str] = {}
    for kind in ("lineage", "round", "pretrain", "loop"):
        for run in client.search_runs([experiment_id], f"tags.`secl.kind` = '{kind}'", max_results=2000):
            name = run.data.tags.get("secl.model_name") or run.data.params.get("tracking.model_name")
            if name:
                found.setdefault(name, run.data.tags.get("secl.variant") or run.data.params.get("variant") or "main")
    return sorted(found.items(), key=lambda kv: (kv[1] != "main", kv[0]))


def lineage(client: MlflowClient, experiment_id: str, model_name: str, variant: str, alias: str,
            videos: bool = True) -> Lineage:
    mv = tracking.alias_version(client, model_name, alias)
    matrix, history, ci, tree = pd.DataFrame(), {}, {}, []
    if mv is not None:
        version = client.get_model_version(model_name, mv)
        matrix, history = tracking.load_matrix(client, version.tags["matrix_run_id"])
        tree = tracking.load_frontier(client, version.tags["matrix_run_id"])
        deployed = {int(v.tags.get("round", "-1")): v for v in client.search_model_versions(f"name = '{model_name}'")
                    if v.tags.get("secl.rejected") != "true"}
        for r in matrix.index:
            v = deployed.get(int(r))
            if v is None or "matrix_run_id" not in v.tags:
                continue
            metrics = client.get_run(v.tags["matrix_run_id"]).data.metrics
            ci[int(r)] = {}
            for s in matrix.columns:
                lo, hi, n = (_metric(metrics, k, s) for k in ("sr_ci_low", "sr_ci_high", "sr_episodes"))
                if lo is not None and hi is not None:
                    ci[int(r)][s] = (lo, hi, n or 0.0)
    runs = client.search_runs([experiment_id], f"tags.`secl.kind` = 'round' and tags.`secl.model_name` = "
                              f"'{model_name}'", order_by=["start_time ASC"], max_results=2000)
    rounds, held = [], {}
    with tempfile.TemporaryDirectory() as tmp:
        for run in runs:
            t = run.data.tags
            status = t.get("secl.status") or run.info.status.lower()
            boundary = t.get("secl.boundary", "(empty)")
            seconds = {k.split("/", 1)[1]: v for k, v in run.data.metrics.items() if k.startswith("stage_seconds/")}
            rounds.append(RoundRun(
                run.info.run_id, run.info.run_name, int(t.get("secl.round", "0")), int(t.get("secl.attempt", "0")),
                status, t.get("secl.reason") or t.get("secl.error", ""),
                [] if boundary == "(empty)" else boundary.split(","),
                read_table(client, run.info.run_id, "evaluation/verdict.json", tmp),
                read_table(client, run.info.run_id, "evaluation/before_after.json", tmp),
                episodes=read_table(client, run.info.run_id, "evaluation/episodes.json", tmp), seconds=seconds))
            if any(k.startswith("held_out/") for k in run.data.metrics):
                for f in client.list_artifacts(run.info.run_id, "held_out"):
                    name = Path(f.path).stem  # episodes_<round>; a retried round 1 measures round 0 again, the same
                    got = read_table(client, run.info.run_id, f.path, tmp) if name.startswith("episodes_") else None
                    if got is not None:
                        held[int(name.split("_")[1])] = got
        # videos of the newest round that has them: the page stays small however many nights ran (older
        # rounds' videos are in their runs' videos/, which the report links to)
        for rr in reversed(rounds) if videos else []:
            rr.videos = _videos(client, rr.run_id, tmp)
            if rr.videos:
                break
        confirmed = None
        for run in client.search_runs([experiment_id], f"tags.`secl.kind` = 'forgetting' and tags.`secl.model_name` "
                                      f"= '{model_name}' and attributes.status = 'FINISHED'",
                                      order_by=["start_time DESC"], max_results=1):
            confirmed = read_table(client, run.info.run_id, "forgetting/confirm.json", tmp)
    return Lineage(model_name, variant, mv, matrix, history, ci, rounds,
                   lineagelog.find(client, experiment_id, model_name), tree, dict(sorted(held.items())), confirmed)


def gather(client: MlflowClient, experiment: str, alias: str = "deployed", models: list[str] | None = None,
           videos: bool = True) -> Report:
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        known = ", ".join(sorted(e.name for e in client.search_experiments())) or "none"
        raise ValueError(f"--experiment: no experiment named '{experiment}' on {client.tracking_uri} "
                         f"(experiments there: {known})")
    names = lineage_names(client, exp.experiment_id)
    if models:
        unknown = [m for m in models if m not in dict(names)]
        if unknown:
            raise ValueError(f"--lineage: {unknown} has no run in experiment '{experiment}' "
                             f"(lineages there: {', '.join(dict(names)) or 'none'})")
        names = [(m, v) for m, v in names if m in models]
    return Report(experiment, exp.experiment_id, client.tracking_uri,
                  [lineage(client, exp.experiment_id, m, v, alias, videos) for m, v in names],
                  finals(client, exp.experiment_id))


def finals(client: MlflowClient, experiment_id: str) -> list[FinalTable]:
    """Every ablation run's final evaluation in the experiment, newest first."""
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for run in client.search_runs([experiment_id], "tags.`secl.kind` = 'ablation'",
                                      order_by=["start_time DESC"], max_results=200):
            t = read_table(client, run.info.run_id, "ablation/final.json", tmp)
            if t is not None:
                out.append(FinalTable(run.info.run_id, run.info.run_name, run.data.params.get("final", "dev"), t))
    return out
