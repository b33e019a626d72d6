"""The lineage run: one long-lived MLflow run per lineage, so the chart view draws rounds as lines.

Round runs and flow (parent) runs each hold one round, so MLflow's chart view can only draw them
as bars. Each lineage (registered model, `variant`) therefore also has one run, tagged
`secl.kind = lineage`, on which every deployed round's row of the round x setting matrix is
logged with `step = round`:

    sr/<setting>, forgetting/<setting>, mean_sr, mean_forgetting, max_forgetting, bwt,
    boundary_size (settings trained in that round), round, version

Its params `variant` and `model_name` group lineages in the chart view. The run is created (and
backfilled from the deployed matrix) the first time a flow touches the lineage, is left FINISHED
(MLflow accepts metrics on finished runs; reconciliation leaves it alone), and gets a row each
time the alias moves. Rejected candidates never appear on it: it is the history of what was
deployed.
"""
from __future__ import annotations

import pandas as pd
from mlflow.tracking import MlflowClient

from sentinel import codeversion, forgetting, roundlog

KIND = "lineage"


def find(client: MlflowClient, experiment_id: str, model_name: str) -> str | None:
    runs = client.search_runs([experiment_id], f"tags.`secl.kind` = '{KIND}' and tags.`secl.model_name` = "
                              f"'{model_name}'", order_by=["start_time ASC"], max_results=1)
    return runs[0].info.run_id if runs else None


def row_metrics(matrix: pd.DataFrame, history: dict[int, list[str]], round_: int) -> dict[str, float]:
    """What the lineage run holds at step `round_`."""
    row = matrix.loc[round_]
    f = forgetting.forgetting(matrix).loc[round_]
    agg = forgetting.round_metrics(matrix).loc[round_]
    measured = row.dropna().index
    return ({f"sr/{s}": float(row[s]) for s in measured} | {f"forgetting/{s}": float(f[s]) for s in measured}
            | {k: float(v) for k, v in agg.items()}
            | {"boundary_size": float(len(history.get(int(round_), []))), "round": float(round_)})


def ensure(client: MlflowClient, experiment_id: str, model_name: str, variant: str, matrix: pd.DataFrame,
           history: dict[int, list[str]], versions: dict[int, str] | None = None) -> tuple[str, bool]:
    """(run id, created): the lineage's run, created and backfilled with every row of `matrix` if it
    has none. Call it under the lineage's writer lock, so two flows never create two."""
    found = find(client, experiment_id, model_name)
    if found is not None:
        return found, False
    run = client.create_run(experiment_id, run_name=f"lineage-{model_name}", tags={
        "secl.kind": KIND, "secl.model_name": model_name, "secl.variant": variant,
        "mlflow.note.content": f"Deployed history of lineage `{model_name}` (variant `{variant}`): one step per "
                               f"round, logged when the alias moves. Open the Chart view to see `sr/<setting>` "
                               f"over rounds.",
        **codeversion.run_tags()})
    rid = run.info.run_id
    client.log_param(rid, "variant", variant)
    client.log_param(rid, "model_name", model_name)
    for r in matrix.index:
        log_round(client, rid, matrix, history, int(r), (versions or {}).get(int(r)))
    client.set_terminated(rid, "FINISHED")
    return rid, True


def log_round(client: MlflowClient, run_id: str, matrix: pd.DataFrame, history: dict[int, list[str]],
              round_: int, version: str | None = None) -> None:
    values = row_metrics(matrix, history, round_)
    if version is not None and str(version).isdigit():
        values["version"] = float(version)
    roundlog.log_step_metrics(client, run_id, values, round_)


def record(client: MlflowClient, experiment_id: str, model_name: str, variant: str, matrix: pd.DataFrame,
           history: dict[int, list[str]], round_: int, version: str) -> str:
    """After the alias moved to `version` (round `round_`): its row on the lineage run."""
    rid, created = ensure(client, experiment_id, model_name, variant, matrix, history, {round_: version})
    if not created:
        log_round(client, rid, matrix, history, round_, version)
    return rid
