"""The flow's executor: a round's fan-out jobs as Prefect's cached, bounded, retried tasks
(flows/tasks.py) on the flow's Dask task runner, started in submission order by Dask priorities
(`sentinel.secl.executor.submit_in_order`); training as the cached task `train-adapter`, in the
flow process. Task names (`measure-<setting>`, `collect-<setting>`, `video-<setting>`,
`train-adapter`) and cache keys are the tasks'."""
from __future__ import annotations

from pathlib import Path

from flows import tasks
from sentinel import codeversion
from sentinel.secl.executor import Model, submit_in_order


class PrefectExecutor:
    """`sentinel.secl.executor.Executor` on Prefect tasks, each bounded by `timeout_s` per attempt.
    `run_id` and `tracking_uri`: where the training task logs its losses live (the round's run)."""

    def __init__(self, timeout_s: float, run_id: str | None = None, tracking_uri: str | None = None):
        self.timeout_s, self.run_id, self.tracking_uri = timeout_s, run_id, tracking_uri

    def submit(self, kind: str, **a):
        code = codeversion.current()[0]  # every cached task takes the code version as an input
        if kind == "measure":
            m: Model = a["model"]
            task_ = tasks.bounded(tasks.measure, self.timeout_s)
            return submit_in_order(lambda: task_.submit(m.checkpoint, m.digest, a["setting"], a["episodes"], code,
                                                        m.artifact_uri, a.get("rollout"), a.get("rule"),
                                                        a.get("seed_offset", 0)))
        if kind == "collect":
            m = a["model"]
            task_ = tasks.bounded(tasks.collect, self.timeout_s)
            return submit_in_order(lambda: task_.submit(m.checkpoint, m.digest, a["setting"], a["cfg"], code,
                                                        m.artifact_uri, a.get("rollout"), a.get("seed_offset", 0)))
        if kind == "video":
            ms: list[Model] = a["models"]
            task_ = tasks.bounded(tasks.video, self.timeout_s)
            return submit_in_order(lambda: task_.submit([m.checkpoint for m in ms], [m.digest for m in ms],
                                                        a["setting"], a["seed"], code,
                                                        [m.artifact_uri for m in ms], a.get("rollout")))
        raise ValueError(f"PrefectExecutor.submit: unknown job kind {kind!r}")

    def train(self, model: Model, dataset_path: str, dataset_digest: str, lora: dict, train: dict, beta: float,
              out_dir: str, rows: str = "every_step", objective: dict | None = None) -> dict:
        args = (model.checkpoint, model.digest, dataset_path, dataset_digest, lora, train, beta,
                codeversion.current()[0], out_dir, self.run_id, self.tracking_uri, rows, objective)
        out = tasks.train_adapter(*args)
        if not Path(out["online_dir"]).exists():  # a cached result whose files are gone (another machine, a clean-up)
            out = tasks.train_adapter.with_options(refresh_cache=True)(*args)
        return out
