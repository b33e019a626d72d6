"""How many rounds a flow run and an ablation arm run (`LoopConfig.rounds`, `retries`): a rejected
round counts with retries 0; with retries, promoted rounds count and a round rejected retries + 1
times is given up. No services."""
from __future__ import annotations

from types import SimpleNamespace

import pytest

from flows import ablation
from flows.runs import next_round
from sentinel.config import LoopConfig


def out(status: str, round_: int, attempt: int = 0) -> dict:
    return {"status": status, "round": round_, "attempt": attempt, "reason": f"{status} reason"}


def test_without_retries_every_round_tried_counts():
    assert next_round([], 2, 0) is None
    assert next_round([out("rejected", 1)], 2, 0) is None
    assert next_round([out("rejected", 1), out("finished", 1, 1)], 2, 0) == "2 round(s) run"


def test_with_retries_promoted_rounds_count_and_a_round_is_given_up_after_its_last_retry():
    runs = [out("finished", 1), out("rejected", 2, 0), out("rejected", 2, 1)]
    assert next_round(runs[:1], 2, 2) is None
    assert next_round(runs, 2, 2) is None                          # round 2 has one retry left
    assert next_round(runs + [out("finished", 2, 2)], 2, 2) == "2 round(s) promoted"
    assert "gave up round 2" in next_round(runs + [out("rejected", 2, 2)], 2, 2)
    assert "3 candidates" in next_round(runs + [out("rejected", 2, 2)], 2, 2)


def test_a_round_that_cannot_go_on_stops_the_flow_run_either_way():
    for retries in (0, 2):
        assert next_round([out("empty-boundary", 1)], 3, retries) == "stopping after round 1: empty-boundary reason"


def test_retries_are_bounded_by_the_collection_blocks_of_a_round():
    with pytest.raises(ValueError, match="retries"):
        LoopConfig(retries=10)
    with pytest.raises(ValueError, match="ablation.retries"):
        ablation.check_arms(["default"], 3, retries=-1)


class Client:
    """A fake MlflowClient holding round runs with (status, attempt) tags."""

    def __init__(self, rounds):
        self.rounds = rounds

    def get_experiment_by_name(self, name):
        return SimpleNamespace(experiment_id="0")

    def search_runs(self, exp, query):
        return [SimpleNamespace(data=SimpleNamespace(tags={"secl.status": s, "secl.attempt": str(a)}))
                for s, a in self.rounds]


def test_a_resumed_ablation_runs_what_its_arm_still_lacks():
    c = Client([("finished", 0), ("rejected", 0), ("failed", 1)])
    assert ablation.rounds_left(c, "e", "default", 3, retries=0) == 1       # finished and rejected both count
    assert ablation.rounds_left(c, "e", "default", 3, retries=2) == 2       # only the promoted one counts
    gave_up = Client([("finished", 0), ("rejected", 0), ("rejected", 1), ("rejected", 2)])
    assert ablation.round_counts(gave_up, "e", "default", 2) == {"promoted": 1, "rejected": 3, "gave_up": True}
    assert ablation.rounds_left(gave_up, "e", "default", 3, retries=2) == 0


def result(setting: str, wins: list[int]):
    from sentinel.boundary import Episode, SettingResult

    return SettingResult(setting=setting, successes=sum(wins), episodes=len(wins),
                         outcomes=[Episode(seed=i, success=bool(w), steps=10) for i, w in enumerate(wins)])


def test_the_recollect_aa_pairs_each_arms_replicates_with_each_other_on_the_same_seeds():
    res = {"W_base": [result("b", [0] * 10), result("m", [1] * 10)],
           "default": [result("b", [1] * 6 + [0] * 4), result("m", [1] * 10)],
           "default-r1": [result("b", [1] * 3 + [0] * 7), result("m", [1] * 9 + [0])],
           "default-r2": [result("b", [1] * 6 + [0] * 4), result("m", [1] * 10)]}
    rows = ablation.recollect_aa(res, ["default", "none"], 3, ["b"], ["m"])
    pairs = [(r["a"], r["b"], r["scope"]) for r in rows]
    assert pairs == [(a, b, s) for a, b in [("default", "default-r1"), ("default", "default-r2"),
                                            ("default-r1", "default-r2")] for s in ("boundary", "mastered")]
    first = rows[0]
    assert (first["diff"], first["gained"], first["lost"], first["n"]) == (-0.3, 0, 3, 10)
    assert rows[2]["diff"] == 0.0 and rows[2]["ci_low"] == rows[2]["ci_high"] == 0.0   # identical replicates
    assert ablation.recollect_aa(res, ["default"], 1, ["b"], ["m"]) == []               # one replicate: no A/A


def test_the_arm_under_test_gets_its_replicates_and_the_controls_theirs():
    counts = ablation.replicate_counts(["default", "placebo", "sharpen", "none"], 3, control_replicates=1)
    assert counts == {"default": 3, "placebo": 1, "sharpen": 1, "none": 1}
    assert ablation.replicate_counts(["placebo", "default"], 2) == {"placebo": 2, "default": 2}
    res = {"W_base": [result("b", [0] * 10)], "default": [result("b", [1] * 6 + [0] * 4)],
           "default-r1": [result("b", [1] * 3 + [0] * 7)], "placebo": [result("b", [1] * 2 + [0] * 8)]}
    pooled = ablation.pool_replicates(res, ["default", "placebo"], {"default": 2, "placebo": 1}, ["b"], [])
    assert (pooled["default"]["replicates"], pooled["placebo"]["replicates"]) == (2, 1)
    rows = ablation.recollect_aa(res, ["default", "placebo"], {"default": 2, "placebo": 1}, ["b"], [])
    assert [(r["a"], r["b"]) for r in rows] == [("default", "default-r1")]   # one placebo replicate: no A/A
    for bad in (0, 4):
        with pytest.raises(ValueError, match=f"ablation.control_replicates .*got {bad}"):
            ablation.check_arms(["default", "placebo"], 3, replicates=3, control_replicates=bad)
