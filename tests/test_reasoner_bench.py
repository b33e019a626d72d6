"""`bench.reasoner`: agreement of a policy's own memory with the state's subtask, the state-subtask
controller's memory rewrite, and argument errors (no simulator)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from bench import reasoner
from envs.observation import LAYOUT
from envs.thoughts import NEW_SUBTASK, Memory
from sentinel.rollout import Rollout

HOVER = "plan : reach above cube a ; lift ; move above cube b ; lower onto cube b now : move above cube b"


def hovering(steps: int) -> np.ndarray:
    """Cube A held, aligned above its place-on point and 3 cm too high: 'lower onto cube B'."""
    obs = np.zeros((steps + 1, 32), np.float32)
    obs[:, LAYOUT["is_grasped"]] = 1.0
    obs[:, LAYOUT["target_minus_object"]] = (0.002, 0.0, -0.03)
    obs[:, LAYOUT["cube_half_size"]], obs[:, LAYOUT["goal_tolerance"]] = 0.02, 0.033
    return obs


def test_agreement_counts_the_decision_steps_whose_memory_names_the_states_subtask():
    T = 8
    memory = tuple([HOVER] * 4 + [HOVER.replace("now : move above cube b", "now : lower onto cube b")] * 4)
    r = Rollout("stack_nominal", "stack", 0, 0, False, T, hovering(T), np.zeros((T, 4), np.float32),
                np.full(T, NEW_SUBTASK, np.int8), memory, ())
    assert reasoner.agreement(reasoner.decisions([r], "stack_cube", 4)) == (1, 2)  # steps 0, 4: wrong, right
    assert reasoner.agreement(reasoner.decisions([r], "stack_cube", 1)) == (4, 8)


def test_confusion_places_the_memory_against_the_states_plan_position():
    pairs = [("lower onto cube b", "move above cube b")] * 3 + [("lower onto cube b", "lower onto cube b"),
             ("release", "lift"), ("grasp", ""), ("grasp", "wave")]
    c = reasoner.confusion(pairs, "stack_cube", top=2)
    assert c["shares"] == {"behind_1": 0.429, "same": 0.143, "behind_3": 0.143, "empty": 0.143,
                           "off_plan": 0.143}
    assert sum(c["shares"].values()) == pytest.approx(1.0, abs=0.01)
    assert c["mismatches"][0] == {"state": "lower onto cube b", "memory": "move above cube b", "steps": 3}
    assert len(c["mismatches"]) == 2


def test_the_state_subtask_controller_rewrites_only_the_current_subtask_of_a_memory(monkeypatch):
    ctl = reasoner.StateSubtaskController.__new__(reasoner.StateSubtaskController)  # no policy: _encode only
    ctl.family = "stack_cube"
    ctl.memories = [Memory(plan=("lift", "move above cube b"), now="move above cube b", reflect="r"), Memory()]
    seen = []
    monkeypatch.setattr(reasoner.SentinelController, "_encode", lambda self, s, rows: seen.append(list(self.memories)))
    ctl._encode(torch.from_numpy(hovering(1)), torch.tensor([0, 1]))
    first, empty = seen[0]
    assert first == Memory(plan=("lift", "move above cube b"), now="lower onto cube b", reflect="r")
    assert empty == Memory()                                               # before the first thought: untouched


def test_bad_arguments_are_refused_before_anything_runs():
    with pytest.raises(SystemExit):
        reasoner.main(["--settings", "stack_nowhere"])
    with pytest.raises(SystemExit):
        reasoner.main(["--episodes", "0"])
    with pytest.raises(SystemExit):
        reasoner.main(["--block", "test"])
