"""Prefect's "timeout in a worker thread" warning, which every fan-out task run would repeat, is
kept once per process (flows/tasks.py `OnceFilter`); other task-run records pass."""
from __future__ import annotations

import logging

from flows import tasks


class Keep(logging.Handler):
    def __init__(self):
        super().__init__(logging.DEBUG)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


def test_the_filter_keeps_the_first_matching_record_and_every_other_one():
    f = tasks.OnceFilter("Timeout of")
    rec = [logging.LogRecord("prefect.task_runs", logging.WARNING, "x", 1, msg, (60,), None)
           for msg in ("Timeout of %s s", "Finished in %s", "Timeout of %s s")]
    assert [f.filter(r) for r in rec] == [True, True, False]


def test_a_flow_of_timed_tasks_in_worker_threads_warns_once(harness):
    from prefect import flow, task

    @task(timeout_seconds=60)
    def one(i: int) -> int:
        return i

    @flow
    def several() -> list[int]:
        return [f.result() for f in [one.submit(i) for i in range(4)]]  # the thread-pool task runner

    logger = logging.getLogger("prefect.task_runs")
    installed = [f for f in logger.filters if isinstance(f, tasks.OnceFilter)]
    assert installed, "flows.tasks installs the filter on import"

    def warned(with_filter: bool) -> int:
        keep = Keep()
        for f in installed:
            logger.removeFilter(f)
        fresh = tasks.OnceFilter(tasks.THREAD_TIMEOUT)
        if with_filter:
            logger.addFilter(fresh)
        logger.addHandler(keep)
        try:
            assert several() == [0, 1, 2, 3]
        finally:
            logger.removeHandler(keep)
            logger.removeFilter(fresh)
            for f in installed:
                logger.addFilter(f)
        assert sum(r.levelno == logging.INFO for r in keep.records) >= 4  # the task runs' own records pass
        return sum("running in a worker thread" in r.getMessage() for r in keep.records)

    assert warned(with_filter=False) == 4  # Prefect's warning, once per task run
    assert warned(with_filter=True) == 1
