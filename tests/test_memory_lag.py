"""`train.memory_lag`: a kept rollout's rows also train under the memory of 1..lag thoughts
earlier, the same state, status and actions; supervised (EC-Gen) rows get no copies (no simulator)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.thoughts import INITIAL, NEW_SUBTASK, NORMAL
from sentinel.checkpoint import save_base
from sentinel.config import AdapterTrainConfig, LoraConfig, TrainConfig, loop_config
from sentinel.data import build_dataset, lagged_memory_rows
from sentinel.learn import train_online_adapter
from sentinel.policy import SentinelPolicy
from sentinel.rollout import Rollout
from tests.test_policy import CFG, TOK

MEMS = ["now : lift"] * 2 + ["now : move above cube b"] * 3 + ["now : lower onto cube b"] * 2


def roll(seed: int, memories: list[str], setting: str = "stack") -> Rollout:
    T = len(memories)
    rng = np.random.default_rng(seed)
    status = np.array([INITIAL] + [NEW_SUBTASK if memories[t] != memories[t - 1] else NORMAL for t in range(1, T)],
                      np.int8)
    return Rollout(setting, "stack the red cube on the green cube", seed, seed, True, T,
                   rng.normal(size=(T + 1, 32)).astype(np.float32), rng.uniform(-1, 1, (T, 4)).astype(np.float32),
                   status, tuple(memories), ())


def memory_of(data, row: int) -> str:
    return TOK.decode(data.memories[data.mem_out[row]].tolist())


def test_each_row_gets_the_memories_before_its_last_changes_and_nothing_else_changes():
    data = build_dataset([roll(0, MEMS), roll(1, ["now : grasp"] * 3)], TOK, CFG)
    assert len(lagged_memory_rows(data, 0)) == len(data)           # off: the same rows
    one = lagged_memory_rows(data, 1)
    assert len(one) == len(data) + 5                               # rows 2..6 of the first episode lag once
    extra = torch.arange(len(data), len(one))
    src = torch.tensor([2, 3, 4, 5, 6])
    for f in ("state", "actions", "action_mask", "status", "episode", "instr"):
        assert torch.equal(getattr(one, f)[extra], getattr(data, f)[src]), f
    assert [memory_of(one, int(r)) for r in extra] == [memory_of(data, 0)] * 3 + [memory_of(data, 2)] * 2
    assert torch.equal(one.mem_in[extra], one.mem_out[extra])      # a rollout's memory is its own before and after
    two = lagged_memory_rows(data, 2)
    assert len(two) == len(data) + 5 + 2                           # the last two rows also lag by two changes
    assert sorted(memory_of(two, r) for r in range(len(data), len(two)) if two.episode[r] == 0
                  and torch.equal(two.state[r], data.state[6])) == sorted([memory_of(data, 0), memory_of(data, 2)])


def test_supervised_rows_get_no_copies_and_a_bad_lag_is_refused():
    data = build_dataset([roll(0, MEMS)], TOK, CFG)
    data.supervised[:] = 1.0
    assert len(lagged_memory_rows(data, 2)) == len(data)
    with pytest.raises(ValueError, match="train.memory_lag"):
        lagged_memory_rows(data, -1)
    with pytest.raises(ValueError, match="memory_lag"):
        AdapterTrainConfig(memory_lag=9)
    with pytest.raises(ValueError, match="memory_lag"):            # pretraining has no such field: refused
        TrainConfig(memory_lag=1)
    assert loop_config("default", ["train.memory_lag=2"]).train.memory_lag == 2


def test_decision_rows_lag_too_and_training_runs(tmp_path):
    dec = build_dataset([roll(0, MEMS * 2)], TOK, CFG, rows="decisions")  # every 4th step
    assert len(lagged_memory_rows(dec, 1)) > len(dec)
    torch.manual_seed(0)
    save_base(SentinelPolicy(CFG, TOK).eval(), tmp_path / "ck")
    said: list[str] = []
    cfg = AdapterTrainConfig(steps=3, batch_size=16, log_every=1, memory_lag=2)
    _, metrics = train_online_adapter(tmp_path / "ck", [roll(0, MEMS), roll(1, MEMS)], LoraConfig(r=4, scope="action"),
                                      cfg, beta=0.0, progress=said.append)
    assert np.isfinite(metrics["flow_loss"])
    assert any("14 rows with a lagging memory beside 14" in s for s in said)
