"""The round's dataset digest, which keys the cached adapter training (`flows.tasks.train_adapter`),
covers every element of the collected data: MLflow's own numpy digest reads only the first 10,000
elements of each array, so two collections that differ after that used to share a key, and the
second round trained nothing and reused the first one's adapter."""
from __future__ import annotations

import dataclasses
from pathlib import Path
from types import SimpleNamespace

import mlflow
import numpy as np
import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from envs.families import INSTRUCTIONS
from flows import tasks
from flows.mlflow_log import MlflowRoundLog
from flows.registry import Deployed
from flows.runs import Round, work_dir
from sentinel import tracking
from sentinel.config import LoopConfig
from sentinel.data import arrays_digest
from sentinel.rollout import Rollout, sampler_seed
from sentinel.secl import collect as collect_stage
from sentinel.secl.collect import Dataset
from sentinel.workers import CollectStats

T = 120  # 4 episodes: obs is 4 x 121 x 32 = 15,488 elements, past MLflow's 10,000


def rollouts() -> list[Rollout]:
    rng = np.random.default_rng(0)
    return [Rollout("pick_cube-default", INSTRUCTIONS["pick_cube"], seed, sampler_seed(seed), True, T,
                    rng.normal(size=(T + 1, 32)).astype(np.float32), rng.normal(size=(T, 4)).astype(np.float32),
                    np.zeros(T, np.int8), ("",) * T, ()) for seed in range(4)]


class Done:
    """A finished future (what `sentinel.secl.executor.gather` reads)."""

    def __init__(self, value):
        self.value = value

    def result(self, timeout=None):
        return self.value


@pytest.fixture(scope="module")
def store(tmp_path_factory, sqlite_uri):
    root = tmp_path_factory.mktemp("digest")
    uri = sqlite_uri(root, "m.db")
    client = MlflowClient(uri, uri)
    return client, client.create_experiment("digest", artifact_location=str(root / "artifacts")), root


def collect(store, rolls: list[Rollout], round_: int) -> tuple[Dataset, str]:
    """`sentinel.secl.collect.finish` of one collect task that kept `rolls`, logged as the flow logs it;
    (dataset, run id)."""
    client, exp, root = store
    run_id = client.create_run(exp).info.run_id
    stats = CollectStats(setting="pick_cube-default", strategy="successes", starts=len(rolls), attempts=1,
                         successes=len(rolls), kept=len(rolls), varying_start_fraction=None,
                         always_success_starts=len(rolls), never_success_starts=0, seconds=0.0, rollouts=rolls)
    deployed = Deployed("1", 0, "ckpt", "ckpt-digest", "models:/pol/1", pd.DataFrame(), {})
    cfg = LoopConfig(work_dir=str(root / f"work-{run_id}"))
    log = MlflowRoundLog(client, Round(run_id, round_, run_id), deployed, cfg)
    path = work_dir(cfg, f"from-v{deployed.version}") / "boundary_successes.npz"
    return collect_stage.finish([Done(stats)], path, cfg.timeouts.task_s, log), run_id


def train_key(dataset: Dataset, run_id: str) -> str:
    """The cache key Prefect computes for the round's `train_adapter` call on `dataset`."""
    inputs = dict(checkpoint="ckpt", digest="ckpt-digest", dataset_path=dataset.path, dataset_digest=dataset.digest,
                  lora={"rank": 8}, train={"steps": 10}, beta=0.1, code="code-key", out_dir=f"out/{run_id}",
                  run_id=run_id, tracking_uri="sqlite:///x.db", rows="every_step", objective=None)
    return tasks.train_adapter.cache_policy.compute_key(task_ctx=SimpleNamespace(task=tasks.train_adapter),
                                                        inputs=inputs, flow_parameters={})


def features(rolls: list[Rollout]) -> dict[str, np.ndarray]:
    return {"obs": np.concatenate([r.obs for r in rolls]), "actions": np.concatenate([r.actions for r in rolls]),
            "steps": np.array([r.steps for r in rolls], np.int64)}


def test_a_change_past_the_10000th_element_retrains_the_same_data_does_not(store):
    client = store[0]
    first, run_a = collect(store, rollouts(), 1)
    again, run_b = collect(store, rollouts(), 2)  # the same data in another run and round
    changed = rollouts()
    changed[-1].obs[-1, -1] += 1e-3  # element 15,487 of obs
    other, run_c = collect(store, changed, 1)

    # MLflow's own digest cannot tell the two collections apart: the case this guards against
    assert mlflow.data.from_numpy(features(rollouts())).digest == mlflow.data.from_numpy(features(changed)).digest

    assert first.digest == again.digest and train_key(first, run_a) == train_key(again, run_b)  # reused
    assert other.digest != first.digest and train_key(other, run_c) != train_key(first, run_a)  # retrained
    for ds, rid in ((first, run_a), (other, run_c)):  # the MLflow dataset input shows the key's digest
        (inp,) = client.get_run(rid).inputs.dataset_inputs
        assert inp.dataset.digest == ds.digest
        assert {t.key: t.value for t in inp.tags} == {"mlflow.data.context": "training"}


def test_what_training_reads_beyond_the_logged_features_changes_the_key(store):
    """The digest is of the saved file that train_adapter loads, not only of the arrays logged to
    MLflow (obs, actions, steps): a status or a step's memory counts too."""
    first, _ = collect(store, rollouts(), 1)
    status = rollouts()
    status[2].status[7] = 1
    memory = rollouts()
    memory[0] = dataclasses.replace(memory[0], step_memory=("",) * (T - 1) + ("now : grasp",))
    assert len({first.digest, collect(store, status, 1)[0].digest, collect(store, memory, 1)[0].digest}) == 3
    with np.load(first.path) as saved:
        assert arrays_digest(saved) == first.digest


def test_arrays_digest_reads_every_element_dtype_and_shape():
    a = {"obs": np.arange(20_000, dtype=np.float32)}
    assert arrays_digest(a) == arrays_digest({"obs": np.arange(20_000, dtype=np.float32)})
    late = {"obs": a["obs"].copy()}
    late["obs"][-1] += 1
    assert arrays_digest(late) != arrays_digest(a)
    assert arrays_digest({"obs": a["obs"].reshape(100, 200)}) != arrays_digest(a)  # same bytes, other shape
    assert arrays_digest({"obs": a["obs"].view(np.int32)}) != arrays_digest(a)  # same bytes, other dtype
    assert arrays_digest({"x": a["obs"]}) != arrays_digest(a)  # other name
    with pytest.raises(TypeError, match="Python objects"):
        arrays_digest({"o": np.array([object()])})


def test_log_dataset_defaults_to_the_full_digest_of_its_features(store):
    """Without `digest=` (pretraining's EC-Gen data), the logged digest is still of every element."""
    client, exp, root = store
    run_id = client.create_run(exp).info.run_id
    feats = features(rollouts())
    digest = tracking.log_dataset(client, run_id, feats, name="ec-gen", source=str(Path(root).resolve()))
    assert digest == arrays_digest(feats)
    (inp,) = client.get_run(run_id).inputs.dataset_inputs
    assert inp.dataset.digest == digest and inp.dataset.name == "ec-gen"


def test_a_replayed_training_set_is_logged_beside_the_fresh_collection(store):
    """`collect.replay`: the round's MLflow run keeps its fresh collection as `dataset/boundary_successes.npz`
    (what later rounds replay from) and adds the training set, its own input and digest, and the counts."""
    from sentinel.secl import replay

    client, exp, root = store
    earlier, _ = collect(store, [dataclasses.replace(r, setting="pull_cube-default") for r in rollouts()], 1)
    fresh, run_id = collect(store, rollouts(), 2)
    log = MlflowRoundLog(client, Round(run_id, 2, run_id), Deployed("1", 0, "ckpt", "ckpt-digest", "models:/pol/1",
                                                                    pd.DataFrame(), {}), LoopConfig())
    mixed = replay.mix(fresh, [earlier.path], 3, 0, Path(fresh.path).parent / "training_set.npz")
    log.replayed(mixed)
    run = client.get_run(run_id)
    assert run.data.metrics["collect/replayed/pull_cube-default"] == 3 and run.data.metrics["collect/trained_on"] == 7
    assert sorted(a.path for a in client.list_artifacts(run_id, "dataset")) == [
        "dataset/boundary_successes.npz", "dataset/training_set.npz"]
    assert {i.dataset.digest for i in run.inputs.dataset_inputs} == {fresh.digest, mixed.dataset.digest}
    assert fresh.digest != mixed.dataset.digest


def test_a_rehearsed_training_set_is_logged_beside_the_fresh_collection(store):
    """`collect.rehearse`: the round's run keeps its boundary collection as `dataset/boundary_successes.npz`
    (what replay reads) and adds the rehearsal's attempts, counts and training set under `rehearse/`."""
    from sentinel.secl import rehearse

    client, exp, root = store
    fresh, run_id = collect(store, rollouts(), 2)
    mastered = [dataclasses.replace(r, setting="pull_cube-default", env_seed=20_000_000 + i)
                for i, r in enumerate(rollouts()[:2])]
    stats = CollectStats(setting="pull_cube-default", strategy="successes", starts=3, attempts=1, successes=2, kept=2,
                         varying_start_fraction=None, always_success_starts=2, never_success_starts=1, seconds=0.0,
                         rollouts=mastered, episodes=[(20_000_000 + i, "collection", i < 2) for i in range(3)])
    log = MlflowRoundLog(client, Round(run_id, 2, run_id), Deployed("1", 0, "ckpt", "ckpt-digest", "models:/pol/1",
                                                                    pd.DataFrame(), {}), LoopConfig())
    mixed = rehearse.mix(fresh, [Done(stats)], Path(fresh.path).parent / "rehearsed_set.npz", 10)
    log.rehearsed(mixed)
    run = client.get_run(run_id)
    assert run.data.metrics["rehearse/kept/pull_cube-default"] == 2 and run.data.metrics["collect/trained_on"] == 6
    assert run.data.metrics["rehearse/episodes/pull_cube-default"] == 3
    assert [a.path for a in client.list_artifacts(run_id, "dataset")] == ["dataset/boundary_successes.npz"]
    assert "rehearse/rehearsed_set.npz" in [a.path for a in client.list_artifacts(run_id, "rehearse")]
    table = client.load_table(exp, "rehearse/episodes.json", run_ids=[run_id])
    assert list(table.namespace) == ["collection"] * 3 and table.success.sum() == 2
    assert {i.dataset.digest for i in run.inputs.dataset_inputs} == {fresh.digest, mixed.dataset.digest}
