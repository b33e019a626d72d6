"""`bench.anatomy`: how a failed episode ends, read from its last recorded step (no simulator)."""
from __future__ import annotations

import numpy as np
import pytest

from bench import anatomy
from envs.observation import LAYOUT
from envs.thoughts import ERROR, NEW_SUBTASK
from sentinel.rollout import Rollout

MOVE = "plan : reach above cube a ; lift ; move above cube b ; lower onto cube b now : move above cube b"
BACK_OFF = "plan : back off from the green cube ; lower onto cube b now : back off from the green cube reflect : off"


def roll(held: list[int], status: int = NEW_SUBTASK, memory: str = MOVE, success: bool = False,
         offset: tuple[float, float, float] = (0.05, 0.0, 0.0)) -> Rollout:
    T = len(held) - 1
    obs = np.zeros((T + 1, 32), np.float32)
    obs[:, LAYOUT["is_grasped"]] = np.asarray(held, np.float32)[:, None]
    obs[:, LAYOUT["target_minus_object"]] = offset
    obs[:, LAYOUT["goal_tolerance"]] = 0.033
    return Rollout("stack_nominal", "stack", 0, 0, success, T, obs, np.zeros((T, 4), np.float32),
                   np.full(T, status, np.int8), tuple([memory] * T), ())


def test_each_way_an_episode_ends_is_told_apart():
    assert anatomy.episode_end(roll([0, 1, 1], success=True), grasps=True) == ("success", "")
    assert anatomy.episode_end(roll([0, 1, 1]), grasps=True) == ("holding_stale_subtask", "move above cube b")
    assert anatomy.episode_end(roll([0, 1, 1], ERROR, BACK_OFF), grasps=True) == \
        ("holding_stale_error", "back off from the green cube")
    assert anatomy.episode_end(roll([0, 1, 0]), grasps=True)[0] == "released_off_target"
    assert anatomy.episode_end(roll([0, 1, 0], offset=(0.02, 0.01, -0.005)), grasps=True)[0] == "released_at_target"
    assert anatomy.episode_end(roll([0, 1, 0], offset=(0.02, 0.01, -0.03)), grasps=True)[0] == "released_off_target"
    assert anatomy.episode_end(roll([0, 0, 0]), grasps=True)[0] == "never_grasped"
    assert anatomy.episode_end(roll([0, 0, 0]), grasps=False)[0] == "not_at_goal"
    assert anatomy.now_subtask("plan : a ; b") == ""


def test_the_summary_counts_every_kind_and_what_the_held_failures_were_stuck_on():
    ends = [(False, "holding_stale_subtask", "move above cube b", "lift")] * 2 + [(True, "success", "", "")] + \
        [(False, "holding_stale_subtask", "lift", "lift"), (False, "never_grasped", "grasp", "grasp")]
    row = anatomy.summary("m", "stack_nominal", ends)
    assert row["successes"] == 1 and row["episodes"] == 5
    assert set(row["kinds"]) == set(anatomy.KINDS) and row["kinds"]["holding_stale_subtask"] == 3
    assert row["stuck_on"] == {"move above cube b": 2, "lift": 1}
    assert row["state_on"] == {"lift": 3} and row["memory_is_state"] == 1  # only the held failures are read


def test_the_state_subtask_is_read_from_the_state_the_last_action_was_chosen_in():
    r = roll([0, 1, 1], offset=(0.05, 0.0, 0.0))      # held, cube A 5 cm off cube B in x, at its height
    r.obs[:, LAYOUT["cube_half_size"]] = 0.02
    assert anatomy.state_subtask(r, "stack_cube") == "lift"           # not clear of cube B's top yet
    r.obs[1, LAYOUT["target_minus_object"]] = (0.05, 0.0, -0.03)     # the step before the end: 3 cm above
    assert anatomy.state_subtask(r, "stack_cube") == "move above cube b"
    assert anatomy.state_subtask(r, "lift_peg") == ""                 # a family without a labeller


def test_later_checkpoints_are_paired_against_the_first_seed_by_seed():
    from envs.settings import load_grid

    a, b = load_grid("default").settings[:2]
    jobs = [("w", a), ("w", b), ("c", a), ("c", b)]
    wins = [[True, False, False, True], [False, False], [True, True, False, False], [True, True]]
    [comp] = anatomy.paired(jobs, [[(won, "", "") for won in w] for w in wins], offset=1000)
    assert (comp["before"], comp["after"]) == ("w", "c")
    *per, pooled = comp["verdicts"]
    assert [v.scope for v in per] == [a.name, b.name]
    assert (per[0].gained, per[0].lost, per[0].diff) == (1, 1, 0.0)
    assert (per[1].gained, per[1].lost, per[1].diff) == (2, 0, 1.0)
    assert (pooled.n, pooled.gained, pooled.lost) == (6, 3, 1) and pooled.diff == pytest.approx(2 / 6)


def test_bad_arguments_are_refused_before_anything_runs():
    with pytest.raises(SystemExit):
        anatomy.main(["--settings", "stack_nowhere"])
    with pytest.raises(SystemExit):
        anatomy.main(["--episodes", "0"])
    with pytest.raises(SystemExit):
        anatomy.main(["--block", "test"])
    with pytest.raises(SystemExit):
        anatomy.main(["--flow-steps", "0"])
    with pytest.raises(SystemExit):
        anatomy.main(["--new-subtask-bias", "1,x"])
    with pytest.raises(SystemExit):
        anatomy.main(["--new-subtask-bias", "0"])


def test_the_bias_controller_raises_only_the_new_subtask_logit_of_the_plain_policy(monkeypatch):
    import torch

    from sentinel import controller as ctl_mod
    from sentinel.policy import SentinelPolicy
    from tests.test_policy import CFG, TOK

    built = []
    monkeypatch.setattr(ctl_mod, "kernels_for", lambda policy, rows: built.append(policy) or None)
    ctl = anatomy.NewSubtaskBiasController(SentinelPolicy(CFG, TOK).eval(), CFG, "stack the red cube", bias=1.5,
                                           engine="compiled")
    ctl.reset([0, 1])
    assert type(ctl.policy) is SentinelPolicy and built and built[-1] is ctl.policy  # kernels of the plain policy
    monkeypatch.setattr(ctl.policy, "status_logits", lambda context: torch.zeros(2, 4))
    out = ctl.status_logits(None)
    assert out[:, NEW_SUBTASK].tolist() == [1.5, 1.5] and out.sum().item() == 3.0
    assert ctl_mod.SentinelController.status_logits(ctl, None).sum().item() == 0.0  # the base controller: unbiased


def test_a_large_bias_makes_every_policy_call_a_new_subtask():
    import torch

    from sentinel.policy import SentinelPolicy
    from tests.test_policy import CFG, TOK

    ctl = anatomy.NewSubtaskBiasController(SentinelPolicy(CFG, TOK).eval(), CFG, "pick up the cube", bias=1e3)
    ctl.reset([0, 1])
    ctl.call(torch.zeros(2, 32))
    assert ctl.status.tolist() == [NEW_SUBTASK, NEW_SUBTASK]
