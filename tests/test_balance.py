"""`train.balance: setting`: every setting's rows drawn equally often in an adapter's training
batches, whatever rows each setting gave; within a setting rows stay uniform (no simulator)."""
from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from envs.thoughts import INITIAL, NORMAL
from sentinel.checkpoint import save_base
from sentinel.config import AdapterTrainConfig, LoraConfig, TrainConfig
from sentinel.data import build_dataset
from sentinel.learn import ContextRows, setting_weights, train_online_adapter
from sentinel.policy import SentinelPolicy
from sentinel.rollout import Rollout
from tests.test_policy import CFG, TOK


def roll(setting: str, seed: int, T: int) -> Rollout:
    rng = np.random.default_rng(seed)
    return Rollout(setting, "pick up the cube", seed, seed, True, T, rng.normal(size=(T + 1, 32)).astype(np.float32),
                   rng.uniform(-1, 1, (T, 4)).astype(np.float32), np.array([INITIAL] + [NORMAL] * (T - 1), np.int8),
                   tuple(["now : reach"] * T), ())


EPISODES = [roll("pick", i, 10) for i in range(5)] + [roll("stack", 9, 4)]  # 50 rows against 4


def drawn_share(rows, n: int = 20000) -> float:
    """The share of `n` drawn rows that come from the stack episode (the dataset's last 4 rows)."""
    idx = torch.arange(len(rows)).float()[:, None]
    rows.actions = idx.expand(len(rows), 1)  # tag each row by its index (sample copies it through)
    batch = rows.sample(n, torch.Generator().manual_seed(0), 16)
    return float((batch["actions"][:, 0] >= 50).double().mean())


def test_every_setting_is_drawn_equally_often_and_rows_uniformly_within_it():
    data = build_dataset(EPISODES, TOK, CFG)
    assert len(data) == 54 and drawn_share(data.subset(torch.arange(54))) == pytest.approx(4 / 54, abs=0.01)
    data.weight = setting_weights(EPISODES, data.episode)
    assert float(data.weight[:50].sum()) == pytest.approx(float(data.weight[50:].sum()))  # each setting: half
    assert torch.unique(data.weight[:50]).numel() == 1                                    # uniform inside pick
    assert drawn_share(data) == pytest.approx(0.5, abs=0.015)                             # groups are ignored
    dec = build_dataset(EPISODES, TOK, CFG, rows="decisions")                             # a subset keeps it
    dec.weight = setting_weights(EPISODES, dec.episode)
    assert float(dec.weight[dec.episode == 5].sum()) == pytest.approx(float(dec.weight[dec.episode < 5].sum()))


def test_the_action_scope_rows_follow_the_weights(tmp_path):
    torch.manual_seed(0)
    core = SentinelPolicy(CFG, TOK).eval()
    data = build_dataset(EPISODES, TOK, CFG)
    assert drawn_share(ContextRows(core, data)) == pytest.approx(4 / 54, abs=0.01)
    data.weight = setting_weights(EPISODES, data.episode)
    assert drawn_share(ContextRows(core, data)) == pytest.approx(0.5, abs=0.015)


def test_training_with_balance_runs_and_episodes_without_a_setting_are_refused(tmp_path):
    torch.manual_seed(0)
    save_base(SentinelPolicy(CFG, TOK).eval(), tmp_path / "ck")
    cfg = AdapterTrainConfig(steps=3, batch_size=16, log_every=1, balance="setting")
    _, metrics = train_online_adapter(tmp_path / "ck", EPISODES, LoraConfig(r=4), cfg, beta=0.0, progress=None)
    assert np.isfinite(metrics["flow_loss"])
    nameless = [dataclasses.replace(EPISODES[0], setting=None)]
    with pytest.raises(ValueError, match="train.balance"):
        train_online_adapter(tmp_path / "ck", nameless, LoraConfig(r=4), cfg, beta=0.0, progress=None)
    with pytest.raises(ValueError, match="balance"):
        AdapterTrainConfig(balance="settings")
    with pytest.raises(ValueError, match="balance"):   # pretraining has no such choice: refused, not ignored
        TrainConfig(balance="setting")
