"""A `bench.secl` store read back by the benchmarks that analyse its lineages (`bench.forgetting`,
`bench.grown`): its MLflow SQLite file, the checkpoint cache beside it, and one lineage with its
registered version per round."""
from __future__ import annotations

import os
from pathlib import Path


def open_store(work: Path):
    """An MLflow client on `work/mlflow.db`, with the environment pointed at the store (model URIs
    resolve there, downloads go to its own cache, as `bench.secl`'s). ValueError when it is absent."""
    if not (work / "mlflow.db").is_file():
        raise ValueError(f"--work: {work} holds no mlflow.db (pass a bench.secl --work directory)")
    from mlflow.tracking import MlflowClient

    uri = f"sqlite:///{work}/mlflow.db"
    os.environ.update(MLFLOW_TRACKING_URI=uri, MLFLOW_REGISTRY_URI=uri, MLFLOW_DISABLE_TELEMETRY="true",
                      SECL_CACHE=str(work / "cache"))
    return MlflowClient(uri, uri)


def read_lineage(client, experiment: str, lineage: str):
    """(experiment id, the lineage as `reports.gather.lineage` reads it, round -> its promoted model
    version). ValueError naming the flag when the experiment or the lineage is not in the store."""
    from reports import gather

    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"--experiment: no experiment '{experiment}' in the store")
    names = dict(gather.lineage_names(client, exp.experiment_id))
    if lineage not in names:
        raise ValueError(f"--lineage: '{lineage}' has no run in '{experiment}' (lineages: {', '.join(names)})")
    lin = gather.lineage(client, exp.experiment_id, lineage, names[lineage], "deployed", videos=False)
    versions = {int(v.tags["round"]): v for v in client.search_model_versions(f"name = '{lineage}'")
                if "round" in v.tags and v.tags.get("secl.rejected") != "true"}
    return exp.experiment_id, lin, versions
