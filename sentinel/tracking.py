"""MLflow tracking and model registry: the only module that talks to MLflow.

Runs are addressed by id through `MlflowClient`, so stages never depend on a thread's
"active run". Model versions are registered idempotently (a `secl.key` tag names the round
that produced them), so a rerun after a crash finds the version instead of adding a duplicate.
"""
from __future__ import annotations

import json
import os
import subprocess
import tempfile
import time
from importlib import metadata
from pathlib import Path

import mlflow
import pandas as pd
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from reports import forgetting
from sentinel.config import TrackingConfig

MATRIX_JSON = "matrix/matrix.json"
CACHE = Path(os.environ.get("SECL_CACHE", Path.home() / ".cache" / "secl"))


class TrackingError(RuntimeError):
    pass


def connect(cfg: TrackingConfig) -> MlflowClient:
    """Point MLflow at the store and check that it answers, before any compute starts."""
    uri = cfg.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
    if not uri:
        raise TrackingError("tracking.tracking_uri: not set (pass it or export MLFLOW_TRACKING_URI)")
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    client = MlflowClient(uri, uri)
    saved = {k: os.environ.get(k) for k in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT")}
    os.environ.update(MLFLOW_HTTP_REQUEST_MAX_RETRIES="1", MLFLOW_HTTP_REQUEST_TIMEOUT="10")  # fail fast here
    try:
        client.search_experiments(max_results=1)
    except Exception as e:  # noqa: BLE001 - any failure here means "unreachable"
        raise TrackingError(f"tracking.tracking_uri: cannot reach the MLflow tracking server at '{uri}': "
                            f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from e
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return client


def experiment_id(client: MlflowClient, name: str) -> str:
    exp = client.get_experiment_by_name(name)
    return exp.experiment_id if exp else client.create_experiment(name)


def resolve_alias(client: MlflowClient, cfg: TrackingConfig) -> ModelVersion:
    try:
        return client.get_model_version_by_alias(cfg.model_name, cfg.alias)
    except MlflowException as e:
        raise TrackingError(f"tracking.alias: alias '{cfg.alias}' names no version of registered model "
                            f"'{cfg.model_name}' (run the pretrain flow first)") from e


def has_alias(client: MlflowClient, cfg: TrackingConfig) -> bool:
    try:
        client.get_model_version_by_alias(cfg.model_name, cfg.alias)
        return True
    except MlflowException:
        return False


def download_checkpoint(client: MlflowClient, mv: ModelVersion) -> Path:
    """The version's policy checkpoint on local disk (cached per model version)."""
    return fetch_checkpoint(f"models:/{mv.name}/{mv.version}", CACHE / "models" / mv.name / str(mv.version))


def fetch_checkpoint(model_uri: str, dst: Path) -> Path:
    """Download a logged policy model once into `dst`; returns the checkpoint directory inside."""
    found = sorted(dst.glob("artifacts/*/policy.json"))
    if not found:
        dst.mkdir(parents=True, exist_ok=True)
        mlflow.artifacts.download_artifacts(artifact_uri=model_uri, dst_path=str(dst))
        found = sorted(dst.glob("artifacts/*/policy.json"))
    if len(found) != 1:
        raise TrackingError(f"model {model_uri} holds {len(found)} policy checkpoints, expected 1")
    return found[0].parent


def versions_tags(round_: int, dataset_digest: str) -> dict[str, str]:
    def ver(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "absent"
    try:
        sha = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, timeout=5,
                             cwd=Path(__file__).parent).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        sha = "unknown"
    return {"round": str(round_), "dataset_digest": dataset_digest, "git_sha": sha,
            "mani_skill_version": ver("mani-skill"), "sapien_version": ver("sapien"), "torch_version": ver("torch")}


def log_policy(run_id: str, checkpoint: Path) -> str:
    """Log the checkpoint as an MLflow pyfunc model of `run_id`; returns its model URI."""
    from sentinel.pyfunc import SentinelPyfunc

    with mlflow.start_run(run_id=run_id, nested=True):
        info = mlflow.pyfunc.log_model(
            name="policy", python_model=SentinelPyfunc(), artifacts={"checkpoint": str(checkpoint)},
            pip_requirements=[f"torch=={metadata.version('torch')}", f"peft=={metadata.version('peft')}",
                              f"mlflow=={metadata.version('mlflow')}"],
        )
    return info.model_uri


def find_version(client: MlflowClient, name: str, key: str) -> ModelVersion | None:
    try:
        found = client.search_model_versions(f"name = '{name}' and tag.`secl.key` = '{key}'")
    except MlflowException:
        return None
    return found[0] if found else None


def register(client: MlflowClient, name: str, model_uri: str, key: str, tags: dict[str, str],
             run_id: str) -> ModelVersion:
    """Register once per key; a half-created version (error before READY) is deleted."""
    existing = find_version(client, name, key)
    if existing is not None:
        return existing
    try:
        client.get_registered_model(name)
    except MlflowException:
        client.create_registered_model(name, description="SECL policy: W_base + consolidated offline adapter")
    from mlflow.store.artifact.utils.models import _parse_model_id_if_present

    mv = client.create_model_version(name, model_uri, run_id=run_id, tags={**tags, "secl.key": key},
                                     model_id=_parse_model_id_if_present(model_uri))
    try:
        for _ in range(60):
            mv = client.get_model_version(name, mv.version)
            if mv.status == "READY":
                return mv
            if mv.status == "FAILED_REGISTRATION":
                break
            time.sleep(0.5)
        raise TrackingError(f"model version {name}/{mv.version} did not become READY ({mv.status})")
    except BaseException:
        client.delete_model_version(name, mv.version)
        raise


def move_alias(client: MlflowClient, name: str, alias: str, version: str) -> None:
    client.set_registered_model_alias(name, alias, version)


def log_matrix(client: MlflowClient, run_id: str, matrix: pd.DataFrame,
               boundary: dict[int, list[str]] | None = None) -> None:
    """Matrix as table (long form), JSON (for continuation), heatmap figure, forgetting table."""
    client.log_table(run_id, data=forgetting.to_long(matrix), artifact_file="matrix/matrix_table.json")
    metrics = forgetting.round_metrics(matrix).reset_index()
    client.log_table(run_id, data=metrics, artifact_file="matrix/forgetting_table.json")
    payload = {"rows": {str(int(r)): {k: float(v) for k, v in row.dropna().items()} for r, row in matrix.iterrows()},
               "boundary": {str(k): v for k, v in (boundary or {}).items()}}
    client.log_dict(run_id, payload, MATRIX_JSON)
    fig = forgetting.heatmap(matrix)
    client.log_figure(run_id, fig, "matrix/heatmap.png")
    import matplotlib.pyplot as plt
    plt.close(fig)


def load_matrix(client: MlflowClient, run_id: str) -> tuple[pd.DataFrame, dict[int, list[str]]]:
    with tempfile.TemporaryDirectory() as tmp:
        path = client.download_artifacts(run_id, MATRIX_JSON, tmp)
        payload = json.loads(Path(path).read_text())
    rows = {int(r): v for r, v in payload["rows"].items()}
    return forgetting.matrix_from_rows(rows), {int(k): v for k, v in payload.get("boundary", {}).items()}


def log_params_flat(client: MlflowClient, run_id: str, cfg, prefix: str = "") -> None:
    """Every config value as a param (nested keys joined by '.')."""
    def flat(d: dict, pre: str) -> dict[str, str]:
        out: dict[str, str] = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{pre}{k}."))
            else:
                out[f"{pre}{k}"] = json.dumps(v) if isinstance(v, (list, type(None))) else str(v)
        return out
    from mlflow.entities import Param
    items = [Param(k, v[:6000]) for k, v in flat(cfg.model_dump(), prefix).items()]
    for i in range(0, len(items), 100):
        client.log_batch(run_id, params=items[i:i + 100])


def log_dataset(client: MlflowClient, run_id: str, features: dict, name: str, source: str,
                context: str = "training") -> str:
    """Log a numpy dataset as an input of `run_id` (mlflow.log_input); returns its digest.
    `source` is where the data lies on the machine that wrote it (it is also logged as an artifact)."""
    from mlflow.entities import DatasetInput, InputTag

    ds = mlflow.data.from_numpy(features=features, source=source, name=name)
    client.log_inputs(run_id, datasets=[DatasetInput(ds._to_mlflow_entity(),
                                                     tags=[InputTag("mlflow.data.context", context)])])
    return ds.digest
