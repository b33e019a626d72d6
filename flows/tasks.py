"""Thin Prefect tasks over the plain stage functions in sentinel/ and envs/.

Fan-out tasks (`measure`, `collect`, `ecgen_shard`) are submitted to the flow's Dask task
runner; their results are cached on their inputs and persisted, so a rerun after a crash
reuses them. `measure` is keyed on the checkpoint's content digest, not its path: the same
model measured in the same setting is never simulated twice, even across flow runs.
"""
from __future__ import annotations

from datetime import timedelta

from prefect import task
from prefect.cache_policies import INPUTS, TASK_SOURCE

from envs.ecgen import ECGenConfig
from envs.settings import Setting
from sentinel import workers
from sentinel.boundary import SettingResult
from sentinel.config import CollectConfig

CACHED = dict(cache_policy=(INPUTS + TASK_SOURCE) - "checkpoint" - "out_dir" - "artifact_uri", persist_result=True,
              cache_expiration=timedelta(days=30))


@task(name="measure", task_run_name="measure-{setting.name}", retries=1, **CACHED)
def measure(checkpoint: str, digest: str, setting: Setting, episodes: int,
            artifact_uri: str | None = None) -> SettingResult:
    return workers.measure_setting(workers.resolve_checkpoint(checkpoint, digest, artifact_uri), setting, episodes)


@task(name="collect", task_run_name="collect-{setting.name}", retries=1, **CACHED)
def collect(checkpoint: str, digest: str, setting: Setting, cfg: CollectConfig,
            artifact_uri: str | None = None) -> workers.CollectStats:
    return workers.collect_setting(workers.resolve_checkpoint(checkpoint, digest, artifact_uri), setting, cfg)


@task(name="ecgen-shard", task_run_name="ecgen-{setting.name}-{shard}", retries=1, **CACHED)
def ecgen_shard(setting: Setting, shard: int, n: int, cfg: ECGenConfig) -> dict[str, bytes]:
    """One EC-Gen shard (ManiSkill trajectory h5 + json + done marker), returned as file
    contents so the flow can store them whichever machine the worker ran on."""
    import tempfile

    from envs.ecgen_data import generate_shard, shard_paths

    with tempfile.TemporaryDirectory() as tmp:
        generate_shard(setting, shard, n, cfg, tmp)
        return {kind: p.read_bytes() for kind, p in shard_paths(tmp, setting, shard).items()}
