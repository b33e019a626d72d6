"""Thin Prefect tasks over the round's job functions (sentinel/secl/executor.py) and envs/.

Fan-out tasks (`measure`, `collect`, `ecgen_shard`) are submitted to the flow's Dask task
runner; their results are cached on their inputs and persisted, so a rerun after a crash
reuses them. `measure` is keyed on the checkpoint's content digest, not its path: the same
model measured in the same setting is never simulated twice, even across flow runs, unless
the code changed: every cached task takes `code`, the code version of the flow
(`sentinel.codeversion`: the git trees of envs/, sentinel/ and flows/, uncommitted changes there,
mani-skill, sapien and torch versions), as an input, so other code never reuses a result.
`train_adapter` is keyed on `dataset_digest`, a hash of every element of every array in the
collected dataset file it reads (`sentinel.data.arrays_digest`, computed by `sentinel.secl.collect.finish`),
not on the file's path.

Each fan-out task is retried once (a timed-out or crashed attempt gets a fresh one); the flow's
executor (flows/executor.py) sets `timeout_seconds` from `config.timeouts.task_s` when it submits
them (`bounded`). Dask runs them in worker threads, where Prefect's timeout cannot interrupt a
blocking call and says so on every task run; that warning is kept once per process (`OnceFilter`):
a hang Python cannot interrupt is the flow's to abandon (docs/operations.md).
"""
from __future__ import annotations

import logging
from datetime import timedelta

from prefect import task
from prefect.cache_policies import INPUTS, TASK_SOURCE

from envs.ecgen import ECGenConfig
from envs.settings import Setting
from sentinel import workers
from sentinel.boundary import SettingResult
from sentinel.config import CollectConfig, RolloutConfig
from sentinel.secl import executor as jobs
from sentinel.secl.executor import Model

CACHED = dict(cache_policy=(INPUTS + TASK_SOURCE) - "checkpoint" - "out_dir" - "artifact_uri", persist_result=True,
              cache_expiration=timedelta(days=30))


class OnceFilter(logging.Filter):
    """Lets the first record whose message starts with `prefix` through, drops the ones after it."""

    def __init__(self, prefix: str):
        super().__init__()
        self.prefix, self.seen = prefix, False

    def filter(self, record: logging.LogRecord) -> bool:
        if not str(record.msg).startswith(self.prefix):
            return True
        first, self.seen = not self.seen, True
        return first


THREAD_TIMEOUT = "Timeout of %s seconds configured for this task, but the task is running in a worker thread"
logging.getLogger("prefect.task_runs").addFilter(OnceFilter(THREAD_TIMEOUT))  # this module is imported once a process


def bounded(task_, timeout_s: float):
    """`task_` with a per-attempt timeout (a hung simulation is interrupted, then retried once)."""
    return task_.with_options(timeout_seconds=timeout_s)


@task(name="measure", task_run_name="measure-{setting.name}", retries=1, **CACHED)
def measure(checkpoint: str, digest: str, setting: Setting, episodes: int, code: str,
            artifact_uri: str | None = None, rollout: RolloutConfig | None = None,
            rule: dict | None = None, seed_offset: int = 0) -> SettingResult:
    """SR over `episodes` seeded episodes; with `rule` (SequentialRule fields but the batch, which
    is the worker's K), stopped as soon as it decides the setting's class."""
    return jobs.measure(Model(checkpoint, digest, artifact_uri), setting, episodes, seed_offset, rollout, rule)


@task(name="collect", task_run_name="collect-{setting.name}", retries=1, **CACHED)
def collect(checkpoint: str, digest: str, setting: Setting, cfg: CollectConfig, code: str,
            artifact_uri: str | None = None, rollout: RolloutConfig | None = None,
            seed_offset: int = 0) -> workers.CollectStats:
    return jobs.collect(Model(checkpoint, digest, artifact_uri), setting, cfg, rollout, seed_offset)


@task(name="video", task_run_name="video-{setting.name}", retries=1, **CACHED)
def video(checkpoints: list[str], digests: list[str], setting: Setting, seed: int, code: str,
          artifact_uris: list[str | None], rollout: RolloutConfig | None = None) -> list:
    """MP4s of one held-out episode (env seed `seed`) of each model, in order (sentinel/video.py)."""
    return jobs.video([Model(c, d, u) for c, d, u in zip(checkpoints, digests, artifact_uris)], setting, seed, rollout)


@task(name="ecgen-shard", task_run_name="ecgen-{setting.name}-{shard}", retries=1, **CACHED)
def ecgen_shard(setting: Setting, shard: int, n: int, cfg: ECGenConfig, code: str) -> dict[str, bytes]:
    """One EC-Gen shard (ManiSkill trajectory h5 + json + done marker), returned as file
    contents so the flow can store them whichever machine the worker ran on."""
    import tempfile

    from envs.ecgen_data import generate_shard, shard_paths

    with tempfile.TemporaryDirectory() as tmp:
        generate_shard(setting, shard, n, cfg, tmp)
        return {kind: p.read_bytes() for kind, p in shard_paths(tmp, setting, shard).items()}


@task(name="train-adapter", cache_policy=(INPUTS + TASK_SOURCE) - "checkpoint" - "dataset_path" - "out_dir"
      - "run_id" - "tracking_uri", persist_result=True)
def train_adapter(checkpoint: str, digest: str, dataset_path: str, dataset_digest: str, lora: dict, train: dict,
                  beta: float, code: str, out_dir: str, run_id: str, tracking_uri: str,
                  rows: str = "every_step", objective: dict | None = None) -> dict:
    """The round's online adapter (in the flow process: it uses every core), saved under `out_dir`.
    Losses go to `run_id` live and come back as `history`, so a cached result can log them too.
    `objective`: learn.train_online_adapter's objective, clip and draws (None: L_flow)."""
    from sentinel import roundlog
    from sentinel.tracking import Client

    live = roundlog.train_logger(Client(tracking_uri, tracking_uri), run_id, "train")
    return jobs.train_adapter(Model(checkpoint, digest), dataset_path, lora, train, beta, out_dir, rows, objective,
                              log_fn=live)
