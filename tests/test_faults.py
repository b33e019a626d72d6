"""Faults a nightly loop meets, through the real flows (`prefect_test_harness`, a real MLflow
SQLite store, real ManiSkill): an MLflow error during registration, a hung simulation, a code
change under a cached measurement, a second writer on the lineage, a grid change.

Order matters inside this module (one store): pretrain, then each fault and the rerun after it.
"""
from __future__ import annotations

import threading
import time
from contextlib import contextmanager
from pathlib import Path

import pytest
import yaml
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from sentinel import tracking
from sentinel.config import TrackingConfig

pytestmark = [pytest.mark.sim, pytest.mark.timeout(900)]


RUNNER: dict[str, str] = {}  # the session's Dask scheduler (conftest `dask_scheduler`), set by `store`


@pytest.fixture(scope="module")
def store(tmp_path_factory, harness, smoke_checkpoint, dask_scheduler, sqlite_uri) -> TrackingConfig:
    from flows.pretrain import pretrain

    RUNNER["address"] = dask_scheduler

    d = tmp_path_factory.mktemp("mlflow-faults")
    uri = sqlite_uri(d)
    MlflowClient(uri, uri).create_experiment("secl-faults", artifact_location=str(d / "artifacts"))
    cfg = TrackingConfig(tracking_uri=uri, experiment="secl-faults", model_name="secl-faults-policy")
    pre = {"tracking": cfg.model_dump(), "checkpoint": str(smoke_checkpoint), "runner.address": dask_scheduler}
    assert pretrain("smoke", pre)["status"] == "trained"
    return cfg


def client(store: TrackingConfig) -> MlflowClient:
    return MlflowClient(store.tracking_uri, store.tracking_uri)


def loop_cfg(store: TrackingConfig, **kw) -> dict:
    """Overrides of the smoke profile: this module's store, the session's Dask workers, no videos and
    no unfused-adapter diagnostic (no test here reads them; tests/test_e2e.py and test_flow_integration.py
    do), and `kw`."""
    return {"tracking": store.model_dump(), "runner.address": RUNNER["address"], "videos": False,
            "evaluate_online": False, **kw}


def versions(store: TrackingConfig) -> list[int]:
    return sorted(int(v.version) for v in client(store).search_model_versions(f"name = '{store.model_name}'"))


def deployed(store: TrackingConfig) -> str:
    return str(client(store).get_model_version_by_alias(store.model_name, "deployed").version)


def last_round(store: TrackingConfig):
    exp = client(store).get_experiment_by_name(store.experiment)
    return client(store).search_runs([exp.experiment_id], "tags.`secl.kind` = 'round'",
                                     order_by=["start_time DESC"], max_results=1)[0]


@contextmanager
def thread_cluster():
    """A Dask cluster of threads in this process, so monkeypatched workers apply to the tasks."""
    from distributed import LocalCluster

    cluster = LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None)
    try:
        yield cluster.scheduler_address
    finally:
        cluster.close()


def test_an_mlflow_error_during_registration_fails_the_round_then_a_rerun_completes(store, monkeypatch):
    from flows.secl import secl

    real = MlflowClient.search_model_versions

    def internal_error(self, *a, **k):
        raise MlflowException("database is locked", error_code="INTERNAL_ERROR")

    monkeypatch.setattr(MlflowClient, "search_model_versions", internal_error)
    with pytest.raises(tracking.MlflowCallError, match="search_model_versions") as e:
        secl("smoke", loop_cfg(store))
    assert store.tracking_uri in str(e.value) and "INTERNAL_ERROR" in str(e.value)
    monkeypatch.setattr(MlflowClient, "search_model_versions", real)
    rnd = last_round(store)
    assert rnd.info.status == "FAILED" and "search_model_versions" in rnd.data.tags["secl.error"]
    assert versions(store) == [1] and deployed(store) == "1"  # nothing registered, the alias did not move

    out = secl("smoke", loop_cfg(store))
    assert out["rounds"][0]["status"] == "finished" and out["rounds"][0]["version"] == "2"
    assert versions(store) == [1, 2] and deployed(store) == "2"
    tags = last_round(store).data.tags
    assert tags["secl.code_version"] and tags["mlflow.source.git.commit"] and tags["prefect.flow_run_id"]


def test_pretraining_never_resets_an_existing_lineage(store, monkeypatch):
    from flows.pretrain import pretrain

    pre = {"tracking": store.model_dump(), "runner.address": RUNNER["address"]}
    c = client(store)
    c.delete_registered_model_alias(store.model_name, "deployed")  # versions exist, the alias does not
    try:
        assert pretrain("smoke", pre)["status"] == "exists"

        def internal_error(self, *a, **k):
            raise MlflowException("connection reset", error_code="INTERNAL_ERROR")

        monkeypatch.setattr(MlflowClient, "get_registered_model", internal_error)
        with pytest.raises(tracking.MlflowCallError, match="get_registered_model"):
            pretrain("smoke", pre)  # an error is not "absent": no retraining, no new round 0
    finally:
        monkeypatch.undo()
        c.set_registered_model_alias(store.model_name, "deployed", "2")
    assert versions(store) == [1, 2] and deployed(store) == "2"


def test_a_second_writer_moving_the_alias_mid_round_stops_the_round(store, monkeypatch):
    from flows import registry
    from flows.secl import secl

    real_register = registry.register

    def pretrain_forced_meanwhile(client_, rnd, cfg, *a, **k):
        client_.set_registered_model_alias(cfg.tracking.model_name, cfg.tracking.alias, "1")
        return real_register(client_, rnd, cfg, *a, **k)

    monkeypatch.setattr(registry, "register", pretrain_forced_meanwhile)
    with pytest.raises(tracking.TrackingError, match="moved from v2 to v1"):
        secl("smoke", loop_cfg(store))
    assert versions(store) == [1, 2] and deployed(store) == "1"
    client(store).set_registered_model_alias(store.model_name, "deployed", "2")


def test_registration_waits_for_the_lineage_lock(store):
    from prefect.concurrency.sync import concurrency

    from flows import lock
    from flows.secl import secl

    name = lock.ensure_lock(store.model_name)
    held, released = threading.Event(), []

    def other_writer():
        with concurrency(name, occupy=1, strict=True):
            held.set()
            time.sleep(8)
            released.append(time.time())

    t = threading.Thread(target=other_writer)
    t.start()
    assert held.wait(60)
    out = secl("smoke", loop_cfg(store))  # every stage is cached now, only registration is new
    t.join()
    assert out["rounds"][0]["status"] == "finished"
    mv = client(store).get_model_version(store.model_name, out["rounds"][0]["version"])
    assert mv.creation_timestamp / 1000 >= released[0] - 0.5, "registered while the other writer held the lock"


def test_a_hung_simulation_is_retried_once_then_fails_the_round(store, monkeypatch):
    from flows import secl as secl_module
    from sentinel import codeversion, workers

    attempts: list[str] = []

    def hang(checkpoint, setting, episodes=None, seed_offset=0, **kw):
        attempts.append(setting.name)
        while True:  # a simulation that never returns
            time.sleep(0.05)

    monkeypatch.setattr(workers, "measure_setting", hang)
    monkeypatch.setattr(secl_module, "dask_address", lambda runner: thread_cluster())
    monkeypatch.setattr(codeversion, "current", lambda: ("hung-code", {"git_commit": "x", "dirty": "clean"}))
    before = versions(store)
    cfg = loop_cfg(store, **{"timeouts.task_s": 3})
    t0 = time.time()
    with pytest.raises(Exception, match="[Tt]imed out"):
        secl_module.secl("smoke", cfg)
    assert time.time() - t0 < 120
    # the first setting's task: one try and one retry, each interrupted; then the round stops
    assert attempts.count("pick_nominal") == 2, attempts
    assert all(attempts.count(s) <= 2 for s in set(attempts)), attempts
    rnd = last_round(store)
    assert rnd.info.status == "FAILED" and "timed out" in rnd.data.tags["secl.error"].lower()
    assert versions(store) == before


def test_a_code_change_invalidates_the_measure_cache(store, monkeypatch, smoke_checkpoint):
    from prefect import flow
    from prefect_dask import DaskTaskRunner

    from envs.settings import load_grid
    from flows.executor import PrefectExecutor
    from sentinel import codeversion, workers
    from sentinel.boundary import SettingResult
    from sentinel.secl import measure
    from sentinel.secl.executor import Model

    simulated: list[str] = []

    def fake_measure(checkpoint, setting, episodes=None, seed_offset=0, **kw):
        simulated.append(setting.name)
        return SettingResult(setting=setting.name, successes=1, episodes=2)

    monkeypatch.setattr(workers, "measure_setting", fake_measure)
    setting = load_grid("smoke").settings[0].model_copy(update={"episodes": 2})
    digest = "digest-of-the-same-checkpoint"

    def measure_in_a_flow() -> None:
        measure.measure(PrefectExecutor(60), Model(str(smoke_checkpoint), digest), [setting], 60)

    def measure_with(code: str) -> None:
        monkeypatch.setattr(codeversion, "current", lambda: (code, {}))
        with thread_cluster() as address:
            flow(measure_in_a_flow).with_options(task_runner=DaskTaskRunner(address=address))()

    measure_with("code-a")
    measure_with("code-a")
    assert simulated == ["pick_nominal"]  # same checkpoint, same code: the cached result
    measure_with("code-b")
    assert simulated == ["pick_nominal", "pick_nominal"]  # other code: measured again


def test_a_round_on_another_grid_is_refused_or_recorded(store, tmp_path):
    from flows.secl import secl

    smoke = yaml.safe_load(Path("envs/grids/smoke.yaml").read_text())
    smoke["settings"] = smoke["settings"][:2] + [{"name": "push_tight_goal", "family": "push_cube",
                                                  "env_kwargs": {"goal_radius": 0.03}}]
    grid = tmp_path / "other.yaml"
    grid.write_text(yaml.safe_dump(smoke))
    exp = client(store).get_experiment_by_name(store.experiment)
    parents = len(client(store).search_runs([exp.experiment_id], "tags.`secl.kind` = 'loop'"))
    before = versions(store)

    with pytest.raises(ValueError, match=r"adds \['push_tight_goal'\] and drops \['push_nominal'\]"):
        secl("smoke", loop_cfg(store, grid=str(grid)))
    assert len(client(store).search_runs([exp.experiment_id], "tags.`secl.kind` = 'loop'")) == parents
    assert versions(store) == before  # refused before any compute

    out = secl("smoke", loop_cfg(store, grid=str(grid), grid_change="record"))
    assert out["rounds"][0]["status"] == "finished"
    mv = client(store).get_model_version_by_alias(store.model_name, "deployed")
    matrix, _ = tracking.load_matrix(client(store), mv.tags["matrix_run_id"])
    k = int(mv.tags["round"])
    assert {"pick_nominal", "push_nominal", "push_tight_goal"} <= set(matrix.columns)
    assert matrix.loc[k, ["pick_nominal", "push_tight_goal"]].notna().all()  # the new setting is kept
    assert matrix.loc[k, "push_nominal"] != matrix.loc[k, "push_nominal"]  # not measured: empty, not dropped
    assert matrix.loc[0, "push_nominal"] == matrix.loc[0, "push_nominal"]  # its history stays
    assert "push_tight_goal" in last_round(store).data.tags["secl.grid_change"]


def test_a_rejected_candidate_is_registered_but_never_deployed_and_the_next_round_retries(store, monkeypatch):
    from flows.secl import secl
    from sentinel.secl import gate

    def reject(test, pooled, cfg, families=None):  # the real verdict, then a gate that always says no
        return gate.Decision(False, "test: mastered settings lost 0.100 pooled")

    monkeypatch.setattr(gate, "decide", reject)
    was, n_versions = deployed(store), len(versions(store))
    # the grid test before this one recorded an extra setting in the lineage: keep recording
    out = secl("smoke", loop_cfg(store, rounds=2, grid_change="record"))
    assert [r["status"] for r in out["rounds"]] == ["rejected", "rejected"], out
    assert deployed(store) == was                       # the alias never moved
    assert len(versions(store)) == n_versions + 2       # both candidates registered, tagged with the reason
    c = client(store)
    rejected = c.search_model_versions(f"name = '{store.model_name}' and tag.parent_version = '{was}' "
                                       "and tag.`secl.rejected` = 'true'")
    assert len(rejected) >= 2
    assert all(v.tags["secl.rejected_reason"].startswith("test: mastered") for v in rejected)
    exp = c.get_experiment_by_name(store.experiment)
    rounds = c.search_runs([exp.experiment_id], f"tags.`mlflow.parentRunId` = '{out['parent_run_id']}'",
                           order_by=["start_time ASC"])
    assert [r.data.tags["secl.status"] for r in rounds] == ["rejected", "rejected"]
    assert rounds[0].data.tags["secl.round"] == rounds[1].data.tags["secl.round"]  # the same round, again
    a0, a1 = (int(r.data.tags["secl.attempt"]) for r in rounds)
    assert a1 == a0 + 1
    digests = [r.inputs.dataset_inputs[0].dataset.digest for r in rounds]
    assert digests[0] != digests[1]                     # the retry collected on new seeds


def test_an_arm_forks_its_own_lineage_from_w_base_and_never_moves_the_main_alias(store):
    from flows.secl import secl

    main_was = deployed(store)
    arm = store.model_copy(update={"model_name": "secl-faults-arm", "base_model": store.model_name})
    out = secl("smoke", loop_cfg(arm, variant="arm", **{"gate.enabled": False}))
    assert out["rounds"][0]["status"] == "finished", out
    assert deployed(store) == main_was
    c = client(store)
    v1, v2 = (c.get_model_version(arm.model_name, v) for v in ("1", "2"))
    w_base = min((v for v in c.search_model_versions(f"name = '{store.model_name}'") if v.tags["round"] == "0"),
                 key=lambda v: int(v.version))
    assert v1.source == w_base.source and v1.tags["forked_from"] == f"{store.model_name}/v{w_base.version}"
    assert v1.tags["matrix_run_id"] == w_base.tags["matrix_run_id"]          # round 0 of the arm = W_base's
    assert v2.tags["secl.variant"] == "arm" and v2.tags["parent_version"] == "1"
    assert str(c.get_model_version_by_alias(arm.model_name, "deployed").version) == "2"
    parent = c.get_run(out["parent_run_id"])
    assert parent.data.tags["secl.variant"] == "arm"
