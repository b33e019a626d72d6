"""Experience replay (`collect.replay`, sentinel/secl/replay.py): what joins a round's training set."""
from __future__ import annotations

from concurrent.futures import Future
from pathlib import Path

import numpy as np
import pytest

from envs.settings import load_grid
from sentinel import workers
from sentinel.boundary import Episode, SettingResult
from sentinel.config import loop_config
from sentinel.rollout import Rollout
from sentinel.secl import measure, replay
from sentinel.secl.collect import Dataset
from sentinel.secl.executor import Model
from sentinel.secl.round import run_round
from sentinel.workers import CollectStats


def roll(setting: str, seed: int, steps: int = 3) -> Rollout:
    return Rollout(setting, "instr", seed, seed, True, steps, np.full((steps + 1, 32), seed, np.float32),
                   np.zeros((steps, 4), np.float32), np.zeros(steps, np.int8), ("",) * steps, ())


def saved(tmp_path, name: str, rolls: list[Rollout]) -> str:
    return str(workers.save_rollouts(rolls, tmp_path / f"{name}.npz"))


def test_replay_takes_each_missing_setting_from_its_newest_round_and_never_a_fresh_one(tmp_path):
    newest = saved(tmp_path, "r2", [roll("a", s) for s in range(100, 110)] + [roll("b", s) for s in range(200, 203)])
    older = saved(tmp_path, "r1", [roll("a", s) for s in range(10, 30)] + [roll("c", s) for s in range(300, 340)])
    fresh = saved(tmp_path, "now", [roll("b", s) for s in range(900, 905)])
    ds = Dataset(fresh, "d", 5, 15)
    out = replay.mix(ds, [newest, older], 4, [0, 0, 3, 0], tmp_path / "train.npz")
    got = workers.load_rollouts(out.dataset.path)
    assert [r.env_seed for r in got[:5]] == list(range(900, 905))  # the fresh rollouts first, all of them
    extra = got[5:]
    assert out.per_setting == {"a": 4, "c": 4}  # b is fresh this round: never replayed
    assert {r.env_seed for r in extra if r.setting == "a"} <= set(range(100, 110))  # from the newest round with a
    assert {r.env_seed for r in extra if r.setting == "c"} <= set(range(300, 340))
    assert len({r.env_seed for r in extra}) == 8  # without replacement
    assert out.sources == {"a": newest, "c": older}
    assert out.dataset.episodes == 13 and out.dataset.transitions == 39 and out.dataset.digest != ds.digest
    again = replay.mix(ds, [newest, older], 4, [0, 0, 3, 0], tmp_path / "again.npz")
    assert again.dataset.digest == out.dataset.digest  # the same seed draws the same rollouts
    other = replay.mix(ds, [newest, older], 4, [0, 0, 4, 0], tmp_path / "other.npz")
    assert other.dataset.digest != out.dataset.digest
    few = replay.mix(ds, [newest], 50, 0, tmp_path / "few.npz")
    assert few.per_setting == {"a": 10}  # a setting with fewer than the cap gives what it has


def test_nothing_to_replay_leaves_the_dataset_as_it_was(tmp_path):
    fresh = saved(tmp_path, "now", [roll("a", s) for s in range(3)])
    ds = Dataset(fresh, "d", 3, 9)
    for sources, n in (([], 8), ([saved(tmp_path, "r1", [roll("a", 7)])], 8), ([fresh], 0)):
        out = replay.mix(ds, sources, n, 0, tmp_path / "train.npz")
        assert out.dataset is ds and out.per_setting == {}
    assert not (tmp_path / "train.npz").exists()


def test_replay_needs_a_strategy_that_keeps_successes():
    with pytest.raises(ValueError, match="collect.replay.*strategy=.advantage."):
        loop_config("default", {"collect.replay": 8, "collect.strategy": "advantage", "collect.hindsight": 0})
    with pytest.raises(ValueError, match="replay"):
        loop_config("default", {"collect.replay": -1})


def test_a_round_with_replay_trains_on_its_own_collection_and_the_earlier_settings(tmp_path):
    """run_round on a fake executor: the adapter is trained on the mixed file, and the dataset the
    round reports (what the flow registers) is that file."""
    cfg = loop_config("smoke", {"collect.replay": 2})
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    earlier = saved(tmp_path, "r1", [roll(ss[0].name, s) for s in range(10)] + [roll("retired", s) for s in range(5)])
    trained_on = []

    class Ex:
        def submit(self, kind, **args):
            s, f = args["setting"], Future()
            if kind == "collect":
                rolls = [roll(s.name, 1000 + i) for i in range(3)] if s.name != ss[0].name else []
                f.set_result(CollectStats(setting=s.name, strategy="successes", starts=3, attempts=1,
                                          successes=len(rolls), kept=len(rolls), varying_start_fraction=None,
                                          always_success_starts=0, never_success_starts=0, seconds=0.0,
                                          rollouts=rolls))
            else:
                n = args["episodes"]
                f.set_result(SettingResult(setting=s.name, successes=n // 2, episodes=n, outcomes=[
                    Episode(seed=args["seed_offset"] + i, success=i < n // 2, steps=5) for i in range(n)]))
            return f

        def train(self, model, dataset_path, dataset_digest, *rest):
            trained_on.append((dataset_path, dataset_digest))
            raise KeyboardInterrupt  # stop the round here: training is what this test is about

    with pytest.raises(KeyboardInterrupt):
        run_round(cfg, ss, Model("ck", "d"), 2, tmp_path / "work", Ex(), replay_from=[earlier])
    (path, digest), = trained_on
    got = workers.load_rollouts(path)
    fresh = {s.name for s in ss[1:]}
    assert {r.setting for r in got[:6]} == fresh and all(r.env_seed >= 1000 for r in got[:6])
    # ss[0] kept nothing this round, so its earlier rollouts are replayed, as is the retired setting's
    assert sorted(r.setting for r in got[6:]) == sorted([ss[0].name] * 2 + ["retired"] * 2)
    with np.load(path) as arrays:
        from sentinel.data import arrays_digest

        assert arrays_digest(arrays) == digest



def test_the_lineage_datasets_follow_the_promoted_parents_back_to_round_0(tmp_path):
    """`tracking.lineage_datasets` on a real MLflow store: v4 (round 3) <- v3 (round 2, no dataset
    logged) <- v2 (round 1) <- v1 (round 0); newest first, each downloaded once."""
    from mlflow.tracking import MlflowClient

    from sentinel import tracking

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    client = MlflowClient(uri, uri)  # the registry too: the suite points the default one at a dead server
    exp = client.create_experiment("replay", artifact_location=str(tmp_path / "artifacts"))
    client.create_registered_model("m")
    parent = None
    for round_, logged in ((0, False), (1, True), (2, False), (3, True)):
        run = client.create_run(exp).info.run_id
        if logged:
            f = workers.save_rollouts([roll(f"round{round_}", round_)],
                                      tmp_path / f"r{round_}" / "boundary_successes.npz")
            client.log_artifact(run, str(f), "dataset")
        tags = {"round": str(round_), "matrix_run_id": run} | ({"parent_version": parent} if parent else {})
        parent = client.create_model_version("m", f"runs:/{run}/model", run, tags=tags).version
    dst = tmp_path / "cache"
    got = tracking.lineage_datasets(client, "m", parent, dst)
    assert [workers.load_rollouts(p)[0].setting for p in got] == ["round3", "round1"]
    mtimes = [Path(p).stat().st_mtime_ns for p in got]
    assert tracking.lineage_datasets(client, "m", parent, dst) == got
    assert [Path(p).stat().st_mtime_ns for p in got] == mtimes  # the second call downloads nothing
