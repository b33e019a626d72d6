"""Adapter training is bit-reproducible on several threads: the same data, seed and code give the
same online adapter twice (without torch's deterministic algorithms, 3 steps of this training on 2
threads came out about 1e-7 apart). No simulator."""
from __future__ import annotations

import numpy as np
import torch

from envs.thoughts import INITIAL, NEW_SUBTASK, NORMAL
from sentinel import train as train_mod
from sentinel.config import SMOKE_CHECKPOINT, loop_config
from sentinel.learn import train_online_adapter
from sentinel.rollout import Rollout

PLAN = ["reach above cube A", "descend", "grasp", "lift", "move above cube B", "lower onto cube B", "release",
        "retreat"]


def labelled(seed: int, steps: int = 64) -> Rollout:
    """A stack rollout labelled from its states as `collect.state_labels` labels one: a plan, then a new
    subtask every 8 steps, so its rows train the monitor and the thought head as well as the action expert."""
    rng = np.random.default_rng(seed)
    status = np.full(steps, NORMAL, np.int8)
    thoughts: list[str | None] = [None] * steps
    status[0], thoughts[0] = INITIAL, "plan : " + " ; ".join(PLAN) + " now : " + PLAN[0]
    for k, t in enumerate(range(8, steps, 8)):
        status[t], thoughts[t] = NEW_SUBTASK, "now : " + PLAN[min(k + 1, len(PLAN) - 1)]
    return Rollout("stack_nominal", "stack the red cube on the green cube", seed, seed, True, steps,
                   rng.normal(size=(steps + 1, 32)).astype(np.float32),
                   rng.uniform(-1, 1, (steps, 4)).astype(np.float32), status, tuple([""] * steps), (),
                   label_thoughts=tuple(thoughts))


def test_two_trainings_on_two_threads_give_the_same_adapter(monkeypatch):
    monkeypatch.setattr(train_mod, "train_threads", lambda: 2)
    cfg = loop_config("default", {})
    rolls = [labelled(i) for i in range(40)]
    steps = cfg.train.model_copy(update={"steps": 3, "log_every": 1000})
    before = torch.are_deterministic_algorithms_enabled()
    adapters = []
    for _ in range(2):
        model, _ = train_online_adapter(SMOKE_CHECKPOINT, rolls, cfg.lora, steps, cfg.secl.beta, progress=None,
                                        rows=cfg.collect.rows)
        adapters.append({k: v.detach().clone() for k, v in model.state_dict().items() if "online" in k})
    assert adapters[0], "no online adapter weights"
    assert all(torch.equal(adapters[0][k], adapters[1][k]) for k in adapters[0])
    assert torch.are_deterministic_algorithms_enabled() == before   # the process's setting is given back
