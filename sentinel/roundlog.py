"""What a round (or the pretrain run) writes to MLflow, as plain functions over run ids."""
from __future__ import annotations

import time

import numpy as np
import pandas as pd
from mlflow.entities import Metric
from mlflow.tracking import MlflowClient

from sentinel import forgetting
from sentinel.boundary import SettingResult


def _batch(client: MlflowClient, run_id: str, values: dict[str, float], step: int, model_id: str | None = None) -> None:
    """`model_id` also links each point to that LoggedModel (the Models view then compares versions)."""
    ts = int(time.time() * 1000)
    items = [Metric(k, float(v), ts, step, model_id=model_id, run_id=run_id if model_id else None)
             for k, v in values.items() if v is not None and np.isfinite(v)]
    for i in range(0, len(items), 500):
        client.log_batch(run_id, metrics=items[i:i + 500])


def log_results(client: MlflowClient, run_ids: list[str], results: list[SettingResult], step: int,
                prefix: str = "sr", model_id: str | None = None) -> None:
    """Per-setting SR, Wilson 95% CI and episode count, with the round as step."""
    vals: dict[str, float] = {}
    for r in results:
        lo, hi = r.ci
        vals |= {f"{prefix}/{r.setting}": r.sr, f"{prefix}_ci_low/{r.setting}": lo,
                 f"{prefix}_ci_high/{r.setting}": hi, f"{prefix}_episodes/{r.setting}": r.episodes}
    for i, rid in enumerate(run_ids):  # the model's own metrics go with the first run (its round run)
        _batch(client, rid, vals, step, model_id if i == 0 else None)


def log_thoughts(client: MlflowClient, run_id: str, results: list[SettingResult], step: int, stage: str) -> str:
    """The policy's thoughts (first episode per setting) as a readable MLflow text artifact
    `thoughts/<stage>_round_<step>.md`, plus `<stage>/reasoning_fraction/<setting>` metrics."""
    lines = [f"# Thoughts of the policy, {stage}, round {step}", "",
             "First evaluation episode of each setting: step, status, generated thought.", ""]
    for r in results:
        lines += [f"## {r.setting}: SR {r.sr:.2f}, reasoned on {r.reasoning_fraction:.0%} of policy calls", ""]
        lines += [f"    {t}" for t in r.thoughts] or ["    (no thoughts)"]
        lines.append("")
    text = "\n".join(lines)
    client.log_text(run_id, text, f"thoughts/{stage}_round_{step}.md")
    _batch(client, run_id, {f"{stage}/reasoning_fraction/{r.setting}": r.reasoning_fraction for r in results}, step)
    return text


def log_round_metrics(client: MlflowClient, run_ids: list[str], matrix: pd.DataFrame, round_: int,
                      model_id: str | None = None) -> None:
    """mean SR, forgetting (per setting and aggregated) and BWT of `round_` from the matrix."""
    per_round = forgetting.round_metrics(matrix).loc[round_]
    f = forgetting.forgetting(matrix).loc[round_]
    vals = {k: float(v) for k, v in per_round.items()} | {f"forgetting/{s}": float(v) for s, v in f.items()}
    for i, rid in enumerate(run_ids):
        _batch(client, rid, vals, round_, model_id if i == 0 else None)


def train_logger(client: MlflowClient, run_id: str, prefix: str):
    def log(metrics: dict[str, float], step: int) -> None:
        _batch(client, run_id, {f"{prefix}/{k}": v for k, v in metrics.items()}, step)
    return log


def log_step_metrics(client: MlflowClient, run_id: str, values: dict[str, float], step: int,
                     model_id: str | None = None) -> None:
    _batch(client, run_id, values, step, model_id)


def model_id(model_uri: str | None) -> str | None:
    """The LoggedModel id of a `models:/m-...` URI (None for a registry or runs:/ URI)."""
    if not model_uri or not model_uri.startswith("models:/m-"):
        return None
    return model_uri.split("/", 1)[1].split("/")[0]
