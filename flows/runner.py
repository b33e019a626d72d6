"""The Dask cluster behind the measure/collect fan-out.

`runner.address` set: use that existing scheduler (workers elsewhere must have this project
installed and reach the MLflow server). Unset: start a local cluster of `n_workers` worker
processes (spawned, one thread each) for the duration of the flow run.
"""
from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from prefect_dask import DaskTaskRunner

from sentinel.config import RunnerConfig


@contextmanager
def dask_address(cfg: RunnerConfig) -> Iterator[str]:
    if cfg.address:
        yield cfg.address
        return
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=cfg.n_workers, threads_per_worker=1, processes=True,
                           dashboard_address=None, host="127.0.0.1")
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def task_runner(address: str) -> DaskTaskRunner:
    return DaskTaskRunner(address=address)
