"""What a `secl` flow run leaves on its parent run when it ends: the lineage's matrix, the rounds'
outcomes, the experiment's HTML report (reports/) with Prefect link and table artifacts, and the
Prefect summary's markdown."""
from __future__ import annotations

import pandas as pd
from mlflow.tracking import MlflowClient

from flows.runs import work_dir
from reports import figures, summary
from sentinel import tracking
from sentinel.config import LoopConfig


def close_parent(client: MlflowClient, cfg: LoopConfig, parent_run_id: str, outcomes: list[dict]) -> str:
    mv = tracking.resolve_alias(client, cfg.tracking)
    matrix, history = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    tracking.log_matrix(client, parent_run_id, matrix, history, figures.heatmap(matrix))
    client.log_dict(parent_run_id, {"rounds": outcomes}, "rounds.json")
    publish_report(client, cfg, parent_run_id, matrix)
    client.set_terminated(parent_run_id, "FINISHED")
    return summary.summary_markdown(cfg, outcomes, matrix, history, mv.version)


def report_url(client: MlflowClient, run_id: str, path: str) -> str:
    """Where a person opens a run's artifact: the MLflow UI's artifact view on a tracking server, the
    file itself on a local store."""
    uri = client.tracking_uri
    run = client.get_run(run_id)
    if uri.startswith(("http://", "https://")):
        return tracking.ui_url(uri, run.info.experiment_id, run_id, f"artifacts/{path}")
    return f"{run.info.artifact_uri.rstrip('/')}/{path}"


def publish_report(client: MlflowClient, cfg: LoopConfig, parent_run_id: str, matrix: pd.DataFrame) -> str | None:
    """The experiment's HTML report (reports/), logged to the parent run as `report/secl_report.html`,
    with a Prefect link artifact to it and a table artifact of the matrix. Everything the rounds
    produced is logged before this; a report that cannot be built is a warning, tagged
    `secl.report_error` on the parent run, not a failed flow."""
    from prefect.artifacts import create_link_artifact, create_table_artifact

    from reports import report

    try:
        path = report.write(client, cfg.tracking.experiment, work_dir(cfg, "reports", parent_run_id),
                            cfg.tracking.alias)
        client.log_artifact(parent_run_id, str(path), "report")
    except Exception as e:  # noqa: BLE001
        client.set_tag(parent_run_id, "secl.report_error", f"{type(e).__name__}: {e}"[:4000])
        print(f"WARNING: the report was not written ({type(e).__name__}: {e}); the rounds are logged as usual")
        return None
    url = report_url(client, parent_run_id, f"report/{report.FILENAME}")
    create_link_artifact(link=url, link_text="SECL report", key="secl-report",
                         description=f"HTML report of experiment '{cfg.tracking.experiment}' (every lineage)")
    table = [{"setting": s, **{f"round {r}": None if pd.isna(matrix.at[r, s]) else round(float(matrix.at[r, s]), 3)
                               for r in matrix.index}} for s in matrix.columns]
    create_table_artifact(table=table, key="secl-matrix",
                          description=f"Held-out SR per setting and round of lineage '{cfg.tracking.model_name}'")
    print(f"report: {url}")
    return url
