"""How a round's fan-out jobs run: one protocol, the jobs themselves, and the plain executors.

A job is a `kind` (measure, collect, video) and its arguments; `Executor.submit(kind, **args)`
returns a future with `.result(timeout)`. The executors here run the job functions of `JOBS`:
`InProcess` at once (tests), `Pool` in a `concurrent.futures` pool (bench.strategies, the
ablation's final evaluation, bench.frontier), `DaskClient` on a plain Dask client (bench.round's
bare round). The flow's executor (`flows/executor.py`) submits Prefect's cached, bounded, retried
tasks instead, which call the same job functions. Training is not fanned out: `Executor.train`
runs `train_adapter` in the calling process (the flow caches it as the task `train-adapter`).

`submit_all` is the one place that orders a round's submissions: longest first (the most env steps
a job can take: failures run to the step limit), so a long setting never starts last and runs
alone at the end. An executor starts jobs in the order they were submitted: Dask through
`submit_in_order`'s priorities, a pool by its queue, `InProcess` trivially.
"""
from __future__ import annotations

import itertools
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from envs.settings import Setting
from sentinel.config import CollectConfig, RolloutConfig

KINDS = ("measure", "collect", "video")


@dataclass(frozen=True)
class Model:
    """A checkpoint as jobs receive it: its directory, its content digest (a cache key) and, where
    workers on other machines must fetch it, the MLflow URI it was logged under."""

    checkpoint: str
    digest: str = ""
    artifact_uri: str | None = None


# ---------------------------------------------------------------- the jobs (run where the executor sends them)

def measure(model: Model, setting: Setting, episodes: int, seed_offset: int = 0,
            rollout: RolloutConfig | None = None, rule: dict | None = None, temperature: float = 1.0):
    """SR over `episodes` seeded episodes from `seed_offset`, sampling at `temperature`; with `rule`
    (SequentialRule fields but the batch, which is the worker's K), stopped as soon as it decides
    the setting's class."""
    from sentinel import workers

    rollout = rollout or RolloutConfig()
    seq = None
    if rule is not None:
        from sentinel.sequential import SequentialRule

        batch = episodes if workers.use_gpu(rollout) else min(rollout.envs_per_worker, episodes)
        seq = SequentialRule(**rule, batch=batch, max_episodes=episodes)
    return workers.measure_setting(workers.resolve_checkpoint(model.checkpoint, model.digest, model.artifact_uri),
                                   setting, episodes, seed_offset=seed_offset, rollout=rollout, rule=seq,
                                   temperature=temperature)


def collect(model: Model, setting: Setting, cfg: CollectConfig, rollout: RolloutConfig | None = None,
            seed_offset: int = 0):
    """The kept rollouts of one boundary setting, on env seeds from `setting.seed + seed_offset`."""
    from sentinel import workers

    return workers.collect_setting(workers.resolve_checkpoint(model.checkpoint, model.digest, model.artifact_uri),
                                   setting, cfg, rollout=rollout, seed_offset=seed_offset)


def video(models: list[Model], setting: Setting, seed: int, rollout: RolloutConfig | None = None) -> list:
    """MP4s of one held-out episode (env seed `seed`) of each model, in order (sentinel/video.py)."""
    from sentinel import video as video_
    from sentinel import workers

    return video_.record([workers.resolve_checkpoint(m.checkpoint, m.digest, m.artifact_uri) for m in models],
                         setting, seed, rollout)


JOBS = {"measure": measure, "collect": collect, "video": video}


def run_job(kind: str, args: dict[str, Any]):
    """One job, in this process (what a pool or a Dask worker is sent)."""
    return JOBS[kind](**args)


def train_adapter(model: Model, dataset_path: str, lora: dict, train: dict, beta: float, out_dir: str,
                  rows: str = "every_step", objective: dict | None = None, log_fn=None, progress=print) -> dict:
    """The round's online adapter, trained in this process on the dataset file and saved under
    `out_dir`; `history` holds every logged point (`log_fn` also gets them live).
    `objective`: learn.train_online_adapter's objective, clip and draws (None: L_flow)."""
    from sentinel import learn, workers
    from sentinel.checkpoint import save_adapter_dir
    from sentinel.config import AdapterTrainConfig, LoraConfig

    history: list[tuple[int, dict[str, float]]] = []

    def log(metrics: dict[str, float], step: int) -> None:
        history.append((step, dict(metrics)))
        if log_fn is not None:
            log_fn(metrics, step)

    episodes = workers.load_rollouts(dataset_path)
    adapter, _ = learn.train_online_adapter(model.checkpoint, episodes, LoraConfig(**lora),
                                            AdapterTrainConfig(**train), beta, log_fn=log, progress=progress,
                                            rows=rows, **(objective or {}))
    return {"online_dir": str(save_adapter_dir(adapter, "online", Path(out_dir) / "online")), "history": history}


# ---------------------------------------------------------------- the protocol and the plain executors

class Executor(Protocol):
    def submit(self, kind: str, **args) -> Any:
        """A future of `JOBS[kind](**args)` (`.result(timeout)`)."""

    def train(self, model: Model, dataset_path: str, dataset_digest: str, lora: dict, train: dict, beta: float,
              out_dir: str, rows: str = "every_step", objective: dict | None = None) -> dict:
        """`train_adapter(...)`'s result, {"online_dir", "history"} (`dataset_digest`: a cache key)."""


class Local:
    """Training in this process, without live logging (what every plain executor does)."""

    progress = None

    def train(self, model: Model, dataset_path: str, dataset_digest: str, lora: dict, train: dict, beta: float,
              out_dir: str, rows: str = "every_step", objective: dict | None = None) -> dict:
        return train_adapter(model, dataset_path, lora, train, beta, out_dir, rows, objective, progress=self.progress)


class InProcess(Local):
    """Each job runs when it is submitted, here (unit tests; the order is the submission order)."""

    def __init__(self):
        self.submitted: list[tuple[str, dict]] = []

    def submit(self, kind: str, **args) -> Future:
        self.submitted.append((kind, args))
        f: Future = Future()
        try:
            f.set_result(run_job(kind, args))
        except Exception as e:  # noqa: BLE001 - the caller sees it at .result(), as from a worker
            f.set_exception(e)
        return f


class Pool(Local):
    """Jobs in a `concurrent.futures` executor (a spawned process pool), started in its queue's order."""

    def __init__(self, pool):
        self.pool = pool

    def submit(self, kind: str, **args) -> Future:
        return self.pool.submit(run_job, kind, args)


class DaskClient(Local):
    """Jobs on a plain Dask `distributed.Client`, started in submission order (`submit_in_order`)."""

    def __init__(self, client):
        self.client = client

    def submit(self, kind: str, **args):
        return submit_in_order(lambda: self.client.submit(run_job, kind, args, pure=False))


# ---------------------------------------------------------------- submission order, results

_SUBMITTED = itertools.count()


def submit_in_order(submit):
    """`submit()` (a Dask or prefect-dask submission) with a Dask priority below every earlier
    submission's, so the scheduler starts tasks in the order they were submitted. Without it Dask
    treats submissions less than `fifo_timeout` (100 ms) apart as simultaneous and breaks the tie
    arbitrarily: a round's longest collection task could start last and run alone at the end.
    Other task runners ignore the annotation."""
    import dask

    with dask.annotate(priority=-next(_SUBMITTED)):
        return submit()


def cost(args: dict) -> int:
    """The most env steps a job can take: its episodes (the setting's, where it names none) at the step limit."""
    s = args["setting"]
    return s.max_episode_steps * args.get("episodes", s.episodes)


def longest_first(jobs: list[dict]) -> list[int]:
    """The jobs' indices in submission order: most env steps first (`cost`), ties in job order."""
    return sorted(range(len(jobs)), key=lambda i: -cost(jobs[i]))


def submit_all(executor: Executor, kind: str, jobs: list[dict]) -> list:
    """Every job of `kind` (each the keyword arguments of one), submitted longest first; the
    futures, in job order."""
    futures = {i: executor.submit(kind, **jobs[i]) for i in longest_first(jobs)}
    return [futures[i] for i in range(len(jobs))]


def gather(futures: list, timeout_s: float) -> list:
    """Results of fan-out futures; a task's own timeout fires first (twice, with its retry), this
    bounds a worker that cannot be interrupted at all."""
    return [f.result(timeout=2 * timeout_s + 120) for f in futures]
