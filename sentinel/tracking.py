"""MLflow tracking and model registry: the only module that talks to MLflow.

Runs are addressed by id through `MlflowClient`, so stages never depend on a thread's
"active run". Model versions are registered idempotently (a `secl.key` tag names the round
that produced them), so a rerun after a crash finds the version instead of adding a duplicate.

Failures fail. `connect` returns a client whose every call raises `MlflowCallError` (naming the
server and the call) when MLflow fails; only RESOURCE_DOES_NOT_EXIST is read as "absent"
(`is_absent`), never any other error. Transient HTTP failures (408, 429, 5xx, refused
connections) are retried with exponential backoff by MLflow's own HTTP client, configured from
`TrackingConfig`; validation errors (4xx) are not retried.
"""
from __future__ import annotations

import hashlib
import inspect
import json
import os
import shutil
import tempfile
import threading
import time
from pathlib import Path

import mlflow
import pandas as pd
import requests
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from sentinel import codeversion, forgetting
from sentinel.config import TrackingConfig

FRONTIER_JSON = "frontier/tree.json"
"""A round run's family tree of the lineage's grid: every setting the frontier admitted up to it."""
MATRIX_JSON = "matrix/matrix.json"
ABSENT = "RESOURCE_DOES_NOT_EXIST"
# MLflow 3.x opens experiments without this tag on its GenAI page
EXPERIMENT_KIND = {"mlflow.experimentKind": "custom_model_development"}


def cache_dir() -> Path:
    """Where downloaded checkpoints are kept (SECL_CACHE, read at call time)."""
    return Path(os.environ.get("SECL_CACHE", Path.home() / ".cache" / "secl"))


class TrackingError(RuntimeError):
    pass


class MlflowCallError(TrackingError, MlflowException):
    """An MLflow call that failed; `error_code` is MLflow's (e.g. INTERNAL_ERROR). Picklable, so a
    Dask worker's failure reaches the flow intact."""

    def __init__(self, server: str, call: str, error: BaseException | None = None, *,
                 error_code: str | None = None, detail: str | None = None):
        self.server, self.call = server, call
        self.error_code = error_code or getattr(error, "error_code", None) or type(error).__name__
        self.detail = detail if detail is not None else (str(error).strip().splitlines() or [""])[0][:300]
        RuntimeError.__init__(self, f"MLflow at {server}: {call} failed ({self.error_code}): {self.detail}")
        self.message = str(self)

    def __reduce__(self):
        return _rebuild_call_error, (self.server, self.call, self.error_code, self.detail)

    def __str__(self) -> str:
        return RuntimeError.__str__(self)


def _rebuild_call_error(server: str, call: str, error_code: str, detail: str) -> MlflowCallError:
    return MlflowCallError(server, call, error_code=error_code, detail=detail)


def is_absent(error: BaseException) -> bool:
    """True only for MLflow's RESOURCE_DOES_NOT_EXIST; any other failure is a failure."""
    return getattr(error, "error_code", None) == ABSENT


_outer = threading.local()


def _describe(args: tuple, kwargs: dict) -> str:
    parts = [repr(a) if isinstance(a, (str, int, float)) else type(a).__name__ for a in args]
    parts += [f"{k}={v!r}" if isinstance(v, (str, int, float)) else f"{k}=..." for k, v in kwargs.items()]
    return ", ".join(p[:80] for p in parts)


def _checked(name: str):
    def call(self, *args, **kwargs):
        fn = getattr(MlflowClient, name)  # looked up per call: patching MlflowClient reaches it
        if getattr(_outer, "active", False):  # MLflow's own nested calls keep their exceptions
            return fn(self, *args, **kwargs)
        _outer.active = True
        try:
            return fn(self, *args, **kwargs)
        except MlflowCallError:
            raise
        except (MlflowException, requests.exceptions.RequestException) as e:
            raise MlflowCallError(self.tracking_uri, f"{name}({_describe(args, kwargs)})", e) from e
        finally:
            _outer.active = False
    call.__name__ = call.__qualname__ = name
    call.__doc__ = getattr(MlflowClient, name).__doc__
    return call


class Client(MlflowClient):
    """MlflowClient whose public calls raise `MlflowCallError` naming the server and the call."""


for _name, _fn in inspect.getmembers(MlflowClient, inspect.isfunction):
    if not _name.startswith("_"):
        setattr(Client, _name, _checked(_name))


def connect(cfg: TrackingConfig) -> Client:
    """Point MLflow at the store, configure retries, and check that it answers, before any compute."""
    uri = cfg.tracking_uri or os.environ.get("MLFLOW_TRACKING_URI")
    if not uri:
        raise TrackingError("tracking.tracking_uri: not set (pass it or export MLFLOW_TRACKING_URI)")
    mlflow.set_tracking_uri(uri)
    mlflow.set_registry_uri(uri)
    # read by MLflow's HTTP client at every request; an explicit environment wins over the config
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", str(cfg.http_retries))
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", str(cfg.http_backoff_factor))
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", str(cfg.http_timeout_s))
    client = Client(uri, uri)
    saved = {k: os.environ.get(k) for k in ("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "MLFLOW_HTTP_REQUEST_TIMEOUT")}
    os.environ.update(MLFLOW_HTTP_REQUEST_MAX_RETRIES="1", MLFLOW_HTTP_REQUEST_TIMEOUT="10")  # fail fast here
    try:
        MlflowClient(uri, uri).search_experiments(max_results=1)
    except Exception as e:  # noqa: BLE001 - any failure here means "unreachable"
        raise TrackingError(f"tracking.tracking_uri: cannot reach the MLflow tracking server at '{uri}': "
                            f"{type(e).__name__}: {str(e).splitlines()[0][:200]}") from e
    finally:
        for k, v in saved.items():
            os.environ.pop(k) if v is None else os.environ.__setitem__(k, v)
    return client


def ui_url(tracking_uri: str, experiment_id: str, run_id: str | None = None, tab: str = "") -> str:
    """A link into the MLflow UI that opens in its "Model training" view. MLflow 3.18's UI picks the
    view from the `workflowType` URL parameter (or the last toggle) and defaults to GenAI, whatever
    the experiment's `mlflow.experimentKind` tag says."""
    page = f"/runs/{run_id}" + (f"/{tab}" if tab else "") if run_id else ""
    return f"{tracking_uri.rstrip('/')}/#/experiments/{experiment_id}{page}?workflowType=machine_learning"


def experiment_id(client: MlflowClient, name: str) -> str:
    exp = client.get_experiment_by_name(name)
    if exp is None:
        return client.create_experiment(name, tags=EXPERIMENT_KIND)
    if "mlflow.experimentKind" not in exp.tags:
        client.set_experiment_tag(exp.experiment_id, *next(iter(EXPERIMENT_KIND.items())))
    return exp.experiment_id


def registered_model(client: MlflowClient, name: str):
    """The registered model, or None if MLflow says it does not exist (any other error raises)."""
    try:
        return client.get_registered_model(name)
    except MlflowException as e:
        if is_absent(e):
            return None
        raise


def alias_version(client: MlflowClient, name: str, alias: str) -> str | None:
    """The version `alias` names, or None (no such model, or no such alias on it)."""
    rm = registered_model(client, name)
    return None if rm is None else (rm.aliases or {}).get(alias)


def resolve_alias(client: MlflowClient, cfg: TrackingConfig) -> ModelVersion:
    version = alias_version(client, cfg.model_name, cfg.alias)
    if version is None:
        raise TrackingError(f"tracking.alias: alias '{cfg.alias}' names no version of registered model "
                            f"'{cfg.model_name}' (run the pretrain flow first)")
    return client.get_model_version(cfg.model_name, str(version))


def round0_version(client: MlflowClient, name: str) -> ModelVersion | None:
    """The model's first round-0 version (W_base: what pretraining registered and arms fork
    from), or None when the model or such a version does not exist."""
    if registered_model(client, name) is None:
        return None
    found = [v for v in client.search_model_versions(f"name = '{name}'") if v.tags.get("round") == "0"]
    return min(found, key=lambda v: int(v.version)) if found else None


def has_alias(client: MlflowClient, cfg: TrackingConfig) -> bool:
    return alias_version(client, cfg.model_name, cfg.alias) is not None


def has_versions(client: MlflowClient, name: str) -> bool:
    """Whether the lineage `name` has any registered version."""
    return registered_model(client, name) is not None and bool(
        client.search_model_versions(f"name = '{name}'", max_results=1))


def download_checkpoint(client: MlflowClient, mv: ModelVersion) -> Path:
    """The version's policy checkpoint on local disk, cached per model version and what it is
    registered from: a model deleted and registered again under the same name (or another store
    with the same model names, sharing the cache) gets the same version numbers with other
    weights, and must not be served the old download."""
    ident = hashlib.sha256(f"{mv.source}|{mv.run_id}|{mv.creation_timestamp}".encode()).hexdigest()[:12]
    return fetch_checkpoint(f"models:/{mv.name}/{mv.version}",
                            cache_dir() / "models" / mv.name / f"{mv.version}-{ident}")


def fetch_checkpoint(uri: str, dst: Path) -> Path:
    """Download a logged policy (a model URI, or an artifact URI of a checkpoint directory) once
    into `dst`; returns the checkpoint directory inside. A partial download is never reused: the
    files land in a temporary sibling that is renamed into place when complete."""
    found = sorted(dst.rglob("policy.json"))
    if not found:
        dst.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{dst.name}-", dir=dst.parent))
        try:
            mlflow.artifacts.download_artifacts(artifact_uri=uri, dst_path=str(tmp))
        except BaseException as e:
            shutil.rmtree(tmp, ignore_errors=True)
            if isinstance(e, MlflowException):
                raise MlflowCallError(mlflow.get_tracking_uri(), f"download_artifacts({uri!r})", e) from e
            raise
        try:
            tmp.rename(dst)
        except OSError:  # another process finished the same download first
            shutil.rmtree(tmp, ignore_errors=True)
        found = sorted(dst.rglob("policy.json"))
    if len(found) != 1:
        raise TrackingError(f"{uri} holds {len(found)} policy checkpoints, expected 1")
    return found[0].parent


def versions_tags(round_: int, dataset_digest: str) -> dict[str, str]:
    key, v = codeversion.current()
    return {"round": str(round_), "dataset_digest": dataset_digest, "git_sha": v["git_commit"],
            "code_version": key, "code_dirty": v["dirty"],
            **{k: val for k, val in v.items() if k.endswith("_version")}}


def log_policy(run_id: str, checkpoint: Path) -> str:
    """Log the checkpoint as an MLflow pyfunc model of `run_id`; returns its model URI. The model
    carries the code it imports (sentinel/, envs/), its signature and explicit pip requirements,
    so it loads and predicts where this repository is not installed (sentinel/pyfunc.py)."""
    from sentinel import pyfunc

    with mlflow.start_run(run_id=run_id, nested=True):
        info = mlflow.pyfunc.log_model(
            name="policy", python_model=pyfunc.SentinelPyfunc(), artifacts={"checkpoint": str(checkpoint)},
            code_paths=pyfunc.code_paths(), signature=pyfunc.signature(), pip_requirements=pyfunc.pip_requirements(),
        )
    # leaving `start_run` ended the run FINISHED; it is still open (a round logs its candidate mid-round), and a
    # crash from here on must leave it RUNNING, which is what the next flow run's reconciliation marks FAILED
    MlflowClient().update_run(run_id, status="RUNNING")
    return info.model_uri


def logged_model_id(client: MlflowClient, model_uri: str) -> str | None:
    """The LoggedModel a model URI names: `models:/m-<id>` (what `log_policy` returns: MLflow's
    `ModelInfo.model_uri` is `models:/<ModelInfo.model_id>`), or a registered version's
    (`models:/<name>/<version>`, as MLflow records it); None for any other URI."""
    from sentinel.roundlog import model_id

    if (mid := model_id(model_uri)) is not None:
        return mid
    parts = model_uri.removeprefix("models:/").split("/") if model_uri.startswith("models:/") else []
    if len(parts) == 2 and parts[1].isdigit():
        return client.get_model_version(parts[0], parts[1]).model_id
    return None


def find_versions(client: MlflowClient, name: str, key: str) -> list[ModelVersion]:
    """Versions registered under `key`, oldest first (an unknown model has none)."""
    found = client.search_model_versions(f"name = '{name}' and tag.`secl.key` = '{key}'")
    return sorted(found, key=lambda mv: int(mv.version))


def find_version(client: MlflowClient, name: str, key: str) -> ModelVersion | None:
    found = find_versions(client, name, key)
    return found[0] if found else None


def register(client: MlflowClient, name: str, model_uri: str, key: str, tags: dict[str, str],
             run_id: str) -> ModelVersion:
    """Register once per key; a half-created version (error before READY) is deleted, and so
    is a duplicate that a retried request created under the same key."""
    existing = find_version(client, name, key)
    if existing is not None:
        return existing
    if registered_model(client, name) is None:
        client.create_registered_model(name, description="SECL policy: W_base + consolidated offline adapter")
    mv = client.create_model_version(name, model_uri, run_id=run_id, tags={**tags, "secl.key": key},
                                     model_id=logged_model_id(client, model_uri))
    try:
        for _ in range(60):
            mv = client.get_model_version(name, mv.version)
            if mv.status == "READY":
                first = find_versions(client, name, key)[0]
                if first.version != mv.version:
                    client.delete_model_version(name, mv.version)
                return first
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
               boundary: dict[int, list[str]] | None = None, figure=None) -> None:
    """Matrix as table (long form), JSON (for continuation), forgetting table, and `figure` (a
    matplotlib Figure of it, drawn by the caller: `reports.figures.heatmap`) as `matrix/heatmap.png`."""
    client.log_table(run_id, data=forgetting.to_long(matrix), artifact_file="matrix/matrix_table.json")
    metrics = forgetting.round_metrics(matrix).reset_index()
    client.log_table(run_id, data=metrics, artifact_file="matrix/forgetting_table.json")
    payload = {"rows": {str(int(r)): {k: float(v) for k, v in row.dropna().items()} for r, row in matrix.iterrows()},
               "boundary": {str(k): v for k, v in (boundary or {}).items()}}
    client.log_dict(run_id, payload, MATRIX_JSON)
    if figure is not None:
        client.log_figure(run_id, figure, "matrix/heatmap.png")
        import matplotlib.pyplot as plt

        plt.close(figure)


def load_matrix(client: MlflowClient, run_id: str) -> tuple[pd.DataFrame, dict[int, list[str]]]:
    with tempfile.TemporaryDirectory() as tmp:
        path = client.download_artifacts(run_id, MATRIX_JSON, tmp)
        payload = json.loads(Path(path).read_text())
    rows = {int(r): v for r, v in payload["rows"].items()}
    return forgetting.matrix_from_rows(rows), {int(k): v for k, v in payload.get("boundary", {}).items()}


def load_frontier(client: MlflowClient, run_id: str) -> list[dict]:
    """The lineage's family tree as of the round run `run_id` (`FRONTIER_JSON`: the admitted
    settings, oldest first); empty where the run has none (W_base's run, a grid never grown)."""
    if not any(a.path == FRONTIER_JSON for a in client.list_artifacts(run_id, "frontier")):
        return []
    with tempfile.TemporaryDirectory() as tmp:
        return json.loads(Path(client.download_artifacts(run_id, FRONTIER_JSON, tmp)).read_text())["admitted"]


DATASET_NPZ = "dataset/boundary_successes.npz"  # a round's fresh collection (its training set may add replay)


def lineage_datasets(client: MlflowClient, model_name: str, version: str, dst: Path) -> list[str]:
    """The fresh collections of `model_name` v`version` and of the promoted versions it descends
    from (`parent_version` tags, back to round 0), newest first, downloaded under `dst` (kept by
    round run, so a later round reuses them): what `collect.replay` draws from."""
    out: list[str] = []
    while True:
        mv = client.get_model_version(model_name, version)
        if int(mv.tags.get("round", "0")) == 0 or "parent_version" not in mv.tags:
            return out
        run_id = mv.tags["matrix_run_id"]
        local = Path(dst) / run_id / DATASET_NPZ
        if not local.exists():
            if any(a.path == DATASET_NPZ for a in client.list_artifacts(run_id, "dataset")):
                tmp = Path(dst) / f"{run_id}.partial"
                shutil.rmtree(tmp, ignore_errors=True)
                tmp.mkdir(parents=True)
                got = client.download_artifacts(run_id, DATASET_NPZ, str(tmp))
                local.parent.mkdir(parents=True, exist_ok=True)
                Path(got).replace(local)  # a partial download is never taken for a whole one
                shutil.rmtree(tmp, ignore_errors=True)
        if local.exists():
            out.append(str(local))
        version = mv.tags["parent_version"]


def flat_params(cfg, prefix: str = "") -> dict[str, str]:
    """Every config value as a string (nested keys joined by '.')."""
    def flat(d: dict, pre: str) -> dict[str, str]:
        out: dict[str, str] = {}
        for k, v in d.items():
            if isinstance(v, dict):
                out.update(flat(v, f"{pre}{k}."))
            else:
                out[f"{pre}{k}"] = json.dumps(v) if isinstance(v, (list, type(None))) else str(v)
        return out
    return {k: v[:6000] for k, v in flat(cfg.model_dump(), prefix).items()}


def describe_model(client: MlflowClient, model_uri: str, cfg, extra: dict[str, str]) -> None:
    """The config that produced a LoggedModel (`models:/m-...`) as its params, so MLflow's Models
    view compares versions by what made them; its metrics are logged with its model_id. Idempotent."""
    from sentinel.roundlog import model_id

    mid = model_id(model_uri)
    if mid is None:
        return
    params = flat_params(cfg) | extra
    have = client.get_logged_model(mid).params  # params are write-once: a rerun logs only what is missing
    items = [(k, v) for k, v in params.items() if k not in have]
    for i in range(0, len(items), 100):
        client.log_model_params(mid, dict(items[i:i + 100]))


def log_params_flat(client: MlflowClient, run_id: str, cfg, prefix: str = "") -> None:
    """Every config value as a param (nested keys joined by '.')."""
    from mlflow.entities import Param
    items = [Param(k, v) for k, v in flat_params(cfg, prefix).items()]
    for i in range(0, len(items), 100):
        client.log_batch(run_id, params=items[i:i + 100])


def log_dataset(client: MlflowClient, run_id: str, features: dict, name: str, source: str,
                context: str = "training", digest: str | None = None) -> str:
    """Log a numpy dataset as an input of `run_id`; returns its digest. `digest`: the content hash
    of what the data's consumer reads (a file holding more arrays than `features`); by default a
    hash of every element of `features` (`sentinel.data.arrays_digest`: MLflow's own digest reads
    only an array's first 10,000 elements). The dataset input carries the same digest, so MLflow
    shows the key that caches training. `source` is where the data lies on the machine that wrote it."""
    from mlflow.entities import Dataset, DatasetInput, InputTag

    from sentinel.data import arrays_digest

    ds = mlflow.data.from_numpy(features=features, source=source, name=name, digest=digest or arrays_digest(features))
    # MlflowClient.log_inputs by run id (mlflow.log_input would need this thread's active run), with
    # the dataset entity built from the dataset's public dict (name, digest, source, schema, profile)
    client.log_inputs(run_id, datasets=[DatasetInput(Dataset(**ds.to_dict()),
                                                     tags=[InputTag("mlflow.data.context", context)])])
    return ds.digest
