"""Where a round's results go: the logger protocol, the no-op logger, and the stage clock.

The round (`sentinel/secl/round.py`) calls one method per thing it produced, in order; a logger
writes it somewhere. The flow's logger (`flows/mlflow_log.py`) writes the round's MLflow run and
the flow log; `NullLog` (benchmarks, tests) writes nothing. The two methods that return a URI
publish a checkpoint where workers on other machines can fetch it (None: use the local path).
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Any, Protocol


class RoundLog(Protocol):
    def stage_seconds(self, stage: str, seconds: float) -> None: ...
    def scheduled(self, plan: Any) -> None: ...
    def measured(self, before: list) -> None: ...
    def selection_measured(self, results: list, budget: int) -> None: ...
    def boundary(self, boundary: list[str], tau_low: float, tau_high: float) -> None: ...
    def frontier(self, growth: Any, measured: list) -> None: ...
    def held_out(self, step: int, results: list) -> None: ...
    def collect_block(self, block: int) -> None: ...
    def collected(self, stats: list, dataset: Any) -> None: ...
    def replayed(self, replayed: Any) -> None: ...
    def rehearsed(self, rehearsed: Any) -> None: ...
    def trained(self, history: list) -> None: ...
    def online_policy(self, checkpoint: str) -> str | None: ...
    def online_measured(self, results: list) -> None: ...
    def fused(self, report: dict, online_dir: str, checkpoint: str) -> str | None: ...
    def evaluated(self, before: list, after: list, boundary: list[str], online: list | None,
                  model_uri: str | None) -> None: ...
    def videos(self, settings: list, results: list) -> int: ...
    def video_error(self, error: Exception) -> None: ...
    def verdict(self, before: list, after: list, table: Any, pooled: dict, model_uri: str | None) -> None: ...
    def gate(self, promote: bool, reason: str, test: dict | None, families: list | None = None) -> None: ...


class NullLog:
    """A logger that keeps nothing (benchmarks: `bench.round`'s bare round)."""

    def __getattr__(self, name: str):
        if name not in RoundLog.__dict__:
            raise AttributeError(name)
        return _nothing


def _nothing(*args, **kwargs) -> None:
    return None


class Clock:
    """Wall time per stage: `seconds[stage]`, and `log.stage_seconds(stage, s)` as each ends."""

    now = staticmethod(time.perf_counter)

    def __init__(self, log: RoundLog):
        self.log = log
        self.seconds: dict[str, float] = {}

    def record(self, stage: str, seconds: float) -> None:
        self.seconds[stage] = seconds
        self.log.stage_seconds(stage, seconds)

    @contextmanager
    def __call__(self, stage: str):
        t0 = self.now()
        try:
            yield
        finally:
            self.record(stage, self.now() - t0)
