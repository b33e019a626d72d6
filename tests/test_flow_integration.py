"""Flows through `prefect_test_harness` against a real MLflow SQLite store and real ManiSkill.

Order matters inside this module (one store): pretrain -> a full round -> a round that fails
in fuse -> a round whose alias move crashes -> the rerun that continues without duplicates.
"""
from __future__ import annotations

import json
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from sentinel import tracking
from sentinel.config import TrackingConfig, loop_config

pytestmark = [pytest.mark.sim, pytest.mark.timeout(900)]


RUNNER: dict[str, str] = {}  # the session's Dask scheduler (conftest `dask_scheduler`), set by `store`


@pytest.fixture(scope="module")
def store(tmp_path_factory, dask_scheduler, sqlite_uri) -> TrackingConfig:
    RUNNER["address"] = dask_scheduler
    d = tmp_path_factory.mktemp("mlflow")
    uri = sqlite_uri(d)
    client = MlflowClient(uri, uri)
    client.create_experiment("secl-it", artifact_location=str(d / "artifacts"))
    return TrackingConfig(tracking_uri=uri, experiment="secl-it", model_name="secl-it-policy")


def loop_cfg(store: TrackingConfig, **kw) -> dict:
    """Overrides of the smoke profile: this module's store, the session's Dask workers, no videos
    (tests/test_e2e.py records and plays them), and `kw`."""
    return {"tracking": store.model_dump(), "runner.address": RUNNER["address"], "videos": False, **kw}


def runs(store: TrackingConfig, kind: str):
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    exp = client.get_experiment_by_name(store.experiment)
    return client.search_runs([exp.experiment_id], f"tags.`secl.kind` = '{kind}'", order_by=["start_time ASC"])


def versions(store: TrackingConfig):
    return MlflowClient(store.tracking_uri, store.tracking_uri).search_model_versions(f"name = '{store.model_name}'")


def test_secl_without_a_registered_model_fails_before_compute(harness, store):
    from flows.secl import secl

    with pytest.raises(tracking.TrackingError, match="alias 'deployed' names no version"):
        secl("smoke", loop_cfg(store))
    assert runs(store, "loop") == []


def test_pretrain_registers_round_zero(harness, store, smoke_checkpoint):
    from flows.pretrain import pretrain

    cfg = {"tracking": store.model_dump(), "checkpoint": str(smoke_checkpoint), "runner.address": RUNNER["address"]}
    out = pretrain("smoke", cfg)
    assert out["status"] == "trained"
    mv = MlflowClient(store.tracking_uri, store.tracking_uri).get_model_version_by_alias(store.model_name, "deployed")
    assert mv.tags["round"] == "0" and mv.tags["matrix_run_id"]
    matrix, _ = tracking.load_matrix(MlflowClient(store.tracking_uri, store.tracking_uri), mv.tags["matrix_run_id"])
    assert list(matrix.index) == [0] and matrix.shape[1] == 3
    (lineage,) = runs(store, "lineage")  # round 0 is the first step of the lineage run
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    assert [m.step for m in client.get_metric_history(lineage.info.run_id, "mean_sr")] == [0]
    assert pretrain("smoke", cfg)["status"] == "exists"  # a second call registers nothing
    assert len(versions(store)) == 1


def test_a_round_end_to_end(harness, store):
    from flows.secl import secl

    out = secl("smoke", loop_cfg(store))
    assert out["rounds"][0]["status"] == "finished", out
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    parent = client.get_run(out["parent_run_id"])
    assert parent.info.status == "FINISHED"
    (rnd,) = [r for r in runs(store, "round") if r.data.tags["mlflow.parentRunId"] == parent.info.run_id]
    assert rnd.info.status == "FINISHED" and rnd.data.tags["secl.round"] == "1"
    (lineage,) = runs(store, "lineage")
    assert sorted(m.step for m in client.get_metric_history(lineage.info.run_id, "mean_sr")) == [0, 1]
    assert {a.path for a in client.list_artifacts(parent.info.run_id, "report")} == {"report/secl_report.html"}
    assert "secl.report_error" not in parent.data.tags
    assert "train/l_ortho" in rnd.data.metrics and "train/flow_loss" in rnd.data.metrics
    assert any(k.startswith("online_sr/") for k in rnd.data.metrics)  # the unfused online adapter, measured
    assert "stage_seconds/collect" in rnd.data.metrics
    assert rnd.data.params["collect.seed_block"] == "0" and rnd.data.params["collect.fresh_starts"] == "True"
    # the paired verdict on held-out seeds: every boundary setting topped up to verdict.boundary_episodes
    cfg = loop_config("smoke", loop_cfg(store))
    assert rnd.data.metrics["verdict/boundary/n"] == 3 * cfg.verdict.boundary_episodes
    assert rnd.data.metrics["verdict/boundary/ci_low"] <= rnd.data.metrics["verdict/boundary/diff"] \
        <= rnd.data.metrics["verdict/boundary/ci_high"]
    assert all(rnd.data.metrics[f"sr_episodes/{s}"] == cfg.verdict.boundary_episodes
               for s in ("pick_nominal", "pick_small_cube_disturbed", "push_nominal"))
    assert any(k.startswith("select/episodes/") for k in rnd.data.metrics)  # sequential selection, own seeds
    episodes = client.load_table(rnd.info.experiment_id, "evaluation/episodes.json", run_ids=[rnd.info.run_id])
    assert len(episodes) == 2 * 3 * cfg.verdict.boundary_episodes and set(episodes["model"]) == {"v1", "candidate"}
    seeds = episodes.groupby(["setting", "model"])["seed"].apply(sorted)
    assert all(seeds[(s, "v1")] == seeds[(s, "candidate")] for s, _ in seeds.index)  # identical starts
    # what the fusion kept: the candidate against the unfused online model, paired on the online model's seeds
    online = client.load_table(rnd.info.experiment_id, "evaluation/online_episodes.json", run_ids=[rnd.info.run_id])
    assert set(online["model"]) == {"online"} and rnd.data.metrics["fusion/vs_online/n"] == len(online)
    fused = episodes[episodes.model == "candidate"].merge(online, on=["setting", "seed"], suffixes=("", "_online"))
    assert len(fused) == len(online) and rnd.data.metrics["fusion/vs_online/diff"] == pytest.approx(
        fused.success.mean() - fused.success_online.mean())
    arts = {a.path for a in client.list_artifacts(rnd.info.run_id, "adapters")}
    assert {"adapters/online", "adapters/offline"} <= arts
    assert rnd.inputs.dataset_inputs, "the training dataset is logged as a run input"
    thoughts = {a.path for a in client.list_artifacts(rnd.info.run_id, "thoughts")}
    assert thoughts == {"thoughts/measure_round_1.md", "thoughts/evaluate_round_1.md"}
    text = client.download_artifacts(rnd.info.run_id, "thoughts/measure_round_1.md")
    assert "## pick_nominal" in open(text).read()
    assert any(k.startswith("measure/reasoning_fraction/") for k in rnd.data.metrics)
    parent_arts = {a.path for a in client.list_artifacts(parent.info.run_id, "matrix")}
    assert {"matrix/matrix_table.json", "matrix/heatmap.png"} <= parent_arts
    mv = client.get_model_version_by_alias(store.model_name, "deployed")
    assert str(mv.version) == "2" and mv.tags["round"] == "1" and mv.tags["parent_version"] == "1"
    for tag in ("git_sha", "dataset_digest", "mani_skill_version", "sapien_version", "torch_version"):
        assert mv.tags[tag]
    matrix, _ = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    assert list(matrix.index) == [0, 1]


def test_failure_inside_a_round_marks_it_failed_and_keeps_the_alias(harness, store, monkeypatch):
    from flows.secl import secl
    from sentinel.secl import adapt

    def boom(*a, **k):
        raise RuntimeError("injected failure in fuse")

    monkeypatch.setattr(adapt, "fuse", boom)
    with pytest.raises(RuntimeError, match="injected failure"):
        secl("smoke", loop_cfg(store))
    failed = runs(store, "round")[-1]
    assert failed.info.status == "FAILED"
    assert "injected failure in fuse" in failed.data.tags["secl.error"]
    assert any(k.startswith("measure/sr/") for k in failed.data.metrics), "what was logged is kept"
    assert runs(store, "loop")[-1].info.status == "FAILED"
    mv = MlflowClient(store.tracking_uri, store.tracking_uri).get_model_version_by_alias(store.model_name, "deployed")
    assert str(mv.version) == "2"
    assert len(versions(store)) == 2


def test_rerun_after_a_crash_continues_without_duplicate_versions(harness, store, monkeypatch):
    from flows.secl import secl

    real_move = tracking.move_alias

    def crash(*a, **k):
        raise RuntimeError("worker died before the alias moved")

    monkeypatch.setattr(tracking, "move_alias", crash)
    with pytest.raises(RuntimeError, match="worker died"):
        secl("smoke", loop_cfg(store))
    assert len(versions(store)) == 3  # the version exists, the alias did not move
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    assert client.get_model_version_by_alias(store.model_name, "deployed").version == 2

    monkeypatch.setattr(tracking, "move_alias", real_move)
    out = secl("smoke", loop_cfg(store))
    assert out["rounds"][0]["status"] == "finished" and out["rounds"][0]["version"] == "3"
    assert len(versions(store)) == 3  # found by its key, not registered again
    mv = MlflowClient(store.tracking_uri, store.tracking_uri).get_model_version_by_alias(store.model_name, "deployed")
    assert str(mv.version) == "3" and mv.tags["round"] == "2"


def test_an_empty_boundary_ends_the_round_cleanly(harness, store, tmp_path):
    from flows.secl import secl

    before = len(versions(store))
    # 6 episodes give SRs in steps of 1/6: nothing can land in [0.9, 0.95]
    out = secl("smoke", loop_cfg(store, **{"secl.tau_low": 0.9, "secl.tau_high": 0.95, "rounds": 3}))
    assert [o["status"] for o in out["rounds"]] == ["empty-boundary"]  # and it stops, not 3 empty rounds
    rnd = runs(store, "round")[-1]
    assert rnd.info.status == "FINISHED" and rnd.data.tags["secl.status"] == "empty-boundary"
    assert rnd.data.tags["secl.boundary"] == "(empty)"
    assert len(versions(store)) == before
    # the parent's report shows every round of the lineage: finished, failed (the injected fault) and empty
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    page = Path(client.download_artifacts(out["parent_run_id"], "report/secl_report.html", str(tmp_path))).read_text()
    for status in ("finished", "failed", "empty-boundary"):
        assert '<span class="status' in page and f">{status}</span>" in page, status
    assert "injected failure in fuse" in page


def test_a_rejected_round_is_retried_on_fresh_seeds_until_its_retries_are_spent(harness, store, monkeypatch):
    """`retries` 1: `rounds` counts promoted rounds; a gate that rejects every candidate gets two
    tries of the round, each on its own collection block, and then the flow run gives up."""
    from flows.secl import secl
    from sentinel.secl import gate

    monkeypatch.setattr(gate, "decide",
                        lambda test, pooled, cfg, families=None: gate.Decision(False, "injected rejection", test))
    deployed = MlflowClient(store.tracking_uri, store.tracking_uri).get_model_version_by_alias(store.model_name,
                                                                                               "deployed").version
    out = secl("smoke", loop_cfg(store, rounds=1, retries=1))
    assert [(o["status"], o["attempt"]) for o in out["rounds"]] == [("rejected", 0), ("rejected", 1)]
    assert len({o["round"] for o in out["rounds"]}) == 1
    tried = runs(store, "round")[-2:]
    assert tried[0].data.params["collect.seed_block"] != tried[1].data.params["collect.seed_block"]
    assert [r.data.tags["secl.status"] for r in tried] == ["rejected", "rejected"]
    mv = MlflowClient(store.tracking_uri, store.tracking_uri).get_model_version_by_alias(store.model_name, "deployed")
    assert mv.version == deployed


def test_a_frontier_round_grows_the_grid_and_the_next_flow_run_starts_on_it(harness, store, monkeypatch, tmp_path):
    """`frontier.min_settings` above the boundary's size: the round's admitted setting (the screening
    is faked here, `tests/test_frontier_stage.py` covers it; the rest of the round is real) is
    measured, collected, judged and a matrix column; its round run logs the grid and the family tree,
    and a later flow run of the lineage starts on the grown grid without a grid change."""
    from envs import frontier as edits
    from envs.settings import load_grid
    from flows.secl import secl
    from sentinel.secl import frontier, gate
    from sentinel.secl.measure import grid_settings

    cfg = loop_config("smoke", loop_cfg(store))
    parent = {s.name: s for s in grid_settings(load_grid(cfg.grid), cfg.eval_episodes)}["pick_nominal"]
    child, edit = edits.edit(parent, "spawn", "easier")

    def grow(executor, model, before, settings, cfg, round_, timeout_s, known=(), check=None):
        return frontier.Growth(admitted=[child], admissions=[edits.Admission.of(edit, child.name, round_, 0.5, 6)])

    monkeypatch.setattr(frontier, "grow", grow)
    monkeypatch.setattr(gate, "decide",
                        lambda test, pooled, cfg, families=None: gate.Decision(True, "injected promotion", test))
    out = secl("smoke", loop_cfg(store, **{"frontier.min_settings": 4, "frontier.held_out": 2,
                                           "frontier.held_out_every": 1}))
    assert out["rounds"][0]["status"] == "finished" and out["rounds"][0]["frontier"][0]["name"] == child.name
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    rnd = runs(store, "round")[-1]
    # held-out settings (every promoted round here): on the round run, its episodes, and the lineage run's chart
    k = out["rounds"][0]["round"]
    assert "held_out/sr" in rnd.data.metrics and len([m for m in rnd.data.metrics if m.startswith("held_out/sr/")]) == 2
    # turned on at round k of a lineage: its baseline is the deployed model's (step k - 1), then the new model's
    assert {a.path for a in client.list_artifacts(rnd.info.run_id, "held_out")} == {
        f"held_out/episodes_{k - 1}.json", f"held_out/episodes_{k}.json"}
    (lineage,) = runs(store, "lineage")
    assert [m.step for m in client.get_metric_history(lineage.info.run_id, "held_out/sr")] == [k - 1, k]
    assert rnd.data.tags["secl.frontier_admitted"] == child.name and child.name in rnd.data.tags["secl.boundary"]
    assert f"measure/sr/{child.name}" in rnd.data.metrics and f"collect/kept/{child.name}" in rnd.data.metrics
    grid = load_grid(client.download_artifacts(rnd.info.run_id, "grid.yaml"))
    assert [s.name for s in grid.settings] == [*parent_names(cfg), child.name] and grid[child.name] == child
    assert tracking.load_frontier(client, rnd.info.run_id) == [out["rounds"][0]["frontier"][0]]
    mv = client.get_model_version_by_alias(store.model_name, "deployed")
    matrix, _ = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    assert child.name in matrix.columns
    monkeypatch.undo()
    from sentinel.secl import schedule

    histories, plan = [], schedule.plan
    monkeypatch.setattr(schedule, "plan", lambda settings, history, *a: histories.append(history) or plan(
        settings, history, *a))
    # the default grid_change 'refuse': the grown grid is the lineage's; the schedule sees its matrix
    again = secl("smoke", loop_cfg(store, **{"schedule.rotate": 1}))
    nxt = runs(store, "round")[-1]
    (seen,) = histories
    assert child.name in seen.columns and seen.index.max() == out["rounds"][0]["round"]
    planned = json.loads(Path(client.download_artifacts(nxt.info.run_id, "schedule.json", str(tmp_path))).read_text())
    assert sorted(planned["measured"] + planned["skipped"]) == sorted([*parent_names(cfg), child.name])
    assert {m[len("measure/sr/"):] for m in nxt.data.metrics if m.startswith("measure/sr/")} == set(planned["measured"])
    assert nxt.info.run_id != rnd.info.run_id and again["rounds"][0]["round"] == out["rounds"][0]["round"] + 1
    assert f"measure/sr/{child.name}" in nxt.data.metrics and "frontier/admitted" not in nxt.data.metrics
    assert tracking.load_frontier(client, nxt.info.run_id) == tracking.load_frontier(client, rnd.info.run_id)
    path = Path(client.download_artifacts(again["parent_run_id"], "report/secl_report.html", str(tmp_path)))
    page = path.read_text()
    assert "Grid family tree" in page and child.name in page and "spawn 0.1 -&gt; 0.05 (easier)" in page
    assert f"change from round {k - 1}</b>" in page and "pairs</td>" in page  # the held-out change, paired
    from reports import results

    rounds = results.lineage_rounds(client, rnd.info.experiment_id, "main")  # the results page's per-round table
    row = rounds[rounds["round"] == out["rounds"][0]["round"]].iloc[-1]  # earlier tests' rounds share the lineage
    assert row["status"] == "finished" and row["admitted"] == 1 and row["grid"] == len(parent_names(cfg)) + 1
    assert row["held_out"] is not None and row["held_out_change"].n == 2 * 6 and rounds.iloc[0]["status"] == "W_base"
    assert row["kept"] >= 1 and results._missing(row["rehearsed"])  # trained on its kept rollouts; no rehearsal
    from tests import browser

    seen = browser.open_report(path, "report_frontier.png")  # as a person sees it: the tree drawn, nothing broken
    assert {"Grid family tree", "Held-out settings"} <= set(seen["headings"]), seen["headings"]
    assert seen["broken_images"] == 0 and 'alt="grid family tree' in page, seen


def test_replay_trains_on_the_rounds_collection_and_the_lineages_earlier_settings(harness, store, monkeypatch,
                                                                                  tmp_path):
    """`collect.replay` through the flow: the round run keeps its fresh collection, logs what replay drew
    from the lineage's earlier round runs (settings this round did not collect, at most `replay` each), and
    the registered version's dataset digest is the training set's."""
    from collections import Counter

    import numpy as np

    from flows.secl import secl
    from sentinel import workers
    from sentinel.data import arrays_digest
    from sentinel.secl import gate

    monkeypatch.setattr(gate, "decide",
                        lambda test, pooled, cfg, families=None: gate.Decision(True, "injected promotion", test))
    out = secl("smoke", loop_cfg(store, **{"collect.replay": 2, "selection.max_boundary": 2}))
    assert out["rounds"][0]["status"] == "finished", out
    client = MlflowClient(store.tracking_uri, store.tracking_uri)
    earlier, rnd = runs(store, "round")[:-1], runs(store, "round")[-1]

    def artifact(path: str) -> str:
        return client.download_artifacts(rnd.info.run_id, path, str(tmp_path / path.replace("/", "_")))

    fresh = workers.load_rollouts(artifact(tracking.DATASET_NPZ))
    replay = json.loads(Path(artifact("collect/replay.json")).read_text())
    drawn = replay["per_setting"]
    assert drawn and not set(drawn) & {r.setting for r in fresh}, (drawn, {r.setting for r in fresh})
    assert all(1 <= n <= 2 for n in drawn.values()) and set(replay["sources"].values()) <= {
        r.info.run_id for r in earlier}
    train_path = artifact("dataset/training_set.npz")
    train = workers.load_rollouts(train_path)
    assert [r.env_seed for r in train[:len(fresh)]] == [r.env_seed for r in fresh]
    assert Counter(r.setting for r in train[len(fresh):]) == Counter(drawn)
    assert rnd.data.metrics["collect/trained_on"] == len(train) and rnd.data.metrics["collect/replayed"] == sum(
        drawn.values())
    mv = client.get_model_version_by_alias(store.model_name, "deployed")
    with np.load(train_path) as arrays:
        assert mv.tags["dataset_digest"] == arrays_digest(arrays)


def parent_names(cfg) -> list[str]:
    from envs.settings import load_grid

    return [s.name for s in load_grid(cfg.grid).settings]


def test_pretrain_generates_ecgen_data_and_trains_the_sentinel_policy(harness, tmp_path, dask_scheduler, sqlite_uri):
    """The pretrain flow without a given checkpoint: EC-Gen shards fan out, L_DCoT trains, the
    data is an MLflow dataset input and the policy's thoughts are an artifact."""
    from flows.pretrain import pretrain

    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    client.create_experiment("secl-ecgen", artifact_location=str(tmp_path / "artifacts"))
    store = TrackingConfig(tracking_uri=uri, experiment="secl-ecgen", model_name="secl-it-ecgen")
    cfg = {"tracking": store.model_dump(), "checkpoint": None, "work_dir": str(tmp_path / "work"), "eval_episodes": 2,
           "episodes_per_setting": 3, "train.steps": 4, "train.batch_size": 32, "train.log_every": 2,
           "runner.address": dask_scheduler}
    out = pretrain("smoke", cfg)
    assert out["status"] == "trained"
    (run,) = runs(store, "pretrain")
    metrics = run.data.metrics
    assert metrics["ecgen/episodes"] >= 1 and metrics["pretrain/thought_loss"] > 0
    assert metrics["pretrain/monitor_loss"] > 0
    assert [d.dataset.name for d in run.inputs.dataset_inputs] == ["ec-gen"]
    assert [a.path for a in client.list_artifacts(run.info.run_id, "thoughts")] == ["thoughts/measure_round_0.md"]
    assert client.list_artifacts(run.info.run_id, "ecgen/pick_distractor")
    shards = list((tmp_path / "work").rglob("shard_*.done"))
    assert len(shards) == 1
