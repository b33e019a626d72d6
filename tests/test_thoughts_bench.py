"""`bench.thoughts`: the reasoner's monitor and thought head on rows labelled from their states, offline."""
from __future__ import annotations

import pytest

from bench import thoughts
from sentinel import workers
from sentinel.config import SMOKE_CHECKPOINT
from tests.test_state_labels import stack_rollout

PLAN = ["reach above cube a", "descend", "grasp", "lift", "move above cube b", "lower onto cube b"]


def test_a_labelled_subtask_moves_on_one_more_than_one_or_back():
    assert thoughts.move(PLAN, "lift", "move above cube b") == "next"
    assert thoughts.move(PLAN, "lift", "lower onto cube b") == "skip"
    assert thoughts.move(PLAN, "lower onto cube b", "reach above cube a") == "back"
    assert thoughts.move(PLAN, "back off from the red cube", "lift") == "skip"   # not a plan subtask


def test_every_decision_row_is_counted_once(tmp_path):
    path = workers.save_rollouts([stack_rollout(i, i % 2 == 0, T=16) for i in range(3)], tmp_path / "d.npz")
    out = thoughts.main(["--dataset", str(path), "--checkpoint", SMOKE_CHECKPOINT])
    (row,) = out["rows"]
    assert row["family"] == "stack_cube" and row["rollouts"] == 3
    assert row["new_rows"] == row["n_next"] + row["n_skip"] + row["n_back"] > 0
    assert 0 <= row["normal_kept"] <= 1 and 0 <= row["new_found"] <= 1


def test_bad_arguments_are_refused_before_anything_loads(tmp_path):
    with pytest.raises(SystemExit):
        thoughts.main(["--dataset", str(tmp_path / "none.npz")])
    path = workers.save_rollouts([stack_rollout(0, True)], tmp_path / "d.npz")
    with pytest.raises(SystemExit):
        thoughts.main(["--dataset", str(path), "--settings", "stack_nowhere"])
    with pytest.raises(SystemExit):
        thoughts.main(["--dataset", str(path), "--settings", "pick_nominal"])   # no rollout of it


def test_train_reads_the_fused_models_beside_the_checkpoint(tmp_path):
    path = workers.save_rollouts([stack_rollout(i, True, T=16) for i in range(3)], tmp_path / "d.npz")
    out = thoughts.main(["--dataset", str(path), "--train", str(path), "--alphas", "0.5,0",
                         "--variant", "default:train.steps=4,train.batch_size=16,train.log_every=2"])
    models = [r["model"] for r in out["rows"]]
    assert models[0] == SMOKE_CHECKPOINT and len(models) == 3
    assert "alpha_0.5" in models[1] and "alpha_0.0" in models[2]
    kept = thoughts.main(["--dataset", str(path), "--train", str(path), "--alphas", "0.5", "--relabel",
                          "--out", str(tmp_path / "kept"), "--variant",
                          "default:train.steps=4,train.batch_size=16,train.log_every=2"])
    assert (tmp_path / "kept" / "online" / "adapter_config.json").is_file()  # for bench.frontier --online
    assert kept["rows"][1]["model"] == str(tmp_path / "kept" / "alpha_0.5")
    with pytest.raises(SystemExit):    # an action-only round leaves the reasoner as it was
        thoughts.main(["--dataset", str(path), "--train", str(path), "--variant", "action_only"])
