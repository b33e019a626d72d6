"""The 'advantage' learning step: failures kept with per-start advantages, trained on FPO's
clipped ratio objective (no simulator)."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from envs.thoughts import INITIAL, NORMAL
from flows.ablation import ARM_CHANGES
from sentinel.checkpoint import save_base
from sentinel.config import NO_STATE_LABELS, LoopConfig, LoraConfig, TrainConfig, loop_config
from sentinel.data import build_dataset
from sentinel.learn import ContextRows, FPOLoss, train_online_adapter
from sentinel.overrides import section
from sentinel.policy import SentinelPolicy
from sentinel.rollout import Rollout
from sentinel.workers import advantage_rollouts, load_rollouts, save_rollouts
from tests.test_policy import CFG, TOK

# the default labels its own kept rollouts: the collect fields that turn it off
NO_LABELS = section(NO_STATE_LABELS, "collect")


def roll(seed: int, success: bool, T: int = 6) -> Rollout:
    rng = np.random.default_rng(seed)
    return Rollout("s", "pick up the cube", seed, seed, success, T, rng.normal(size=(T + 1, 32)).astype(np.float32),
                   rng.uniform(-1, 1, (T, 4)).astype(np.float32), np.array([INITIAL] + [NORMAL] * (T - 1), np.int8),
                   tuple(["now : reach"] * T), ())


def test_advantages_are_centred_per_start_and_the_budget_counts_successes():
    groups = [[roll(0, True), roll(1, False), roll(2, False), roll(3, False)],
              [roll(4, True), roll(5, True), roll(6, True), roll(7, False)],
              [roll(8, True), roll(9, False), roll(10, True), roll(11, False)]]
    kept = advantage_rollouts(groups, budget=100)
    assert len(kept) == 12 and sum(not r.success for r in kept) == 6
    for i in range(0, 12, 4):                                      # each start's advantages sum to 0
        assert sum(r.advantage for r in kept[i:i + 4]) == pytest.approx(0.0)
    assert [r.advantage for r in kept[:4]] == [0.75, -0.25, -0.25, -0.25]
    assert len(advantage_rollouts(groups, budget=3)) == 8          # whole starts, until 3 successes are in
    assert all(r.advantage is None for g in groups for r in g)     # the originals are left alone


def test_saved_rollouts_keep_outcome_and_advantage(tmp_path):
    rolls = advantage_rollouts([[roll(0, True), roll(1, False)]], budget=10)
    back = load_rollouts(save_rollouts(rolls, tmp_path / "d.npz"))
    assert [(r.success, r.advantage) for r in back] == [(True, 0.5), (False, -0.5)]
    plain = load_rollouts(save_rollouts([roll(2, True)], tmp_path / "p.npz"))
    assert plain[0].success and plain[0].advantage is None


def test_rows_carry_their_episodes_advantage_and_mixing_is_refused():
    a, b = dataclasses.replace(roll(0, True), advantage=0.5), dataclasses.replace(roll(1, False), advantage=-0.5)
    data = build_dataset([a, b], TOK, CFG)
    assert data.advantage.tolist() == [0.5] * 6 + [-0.5] * 6
    assert build_dataset([a, b], TOK, CFG, rows="decisions").advantage.tolist() == [0.5] * 3 + [-0.5] * 3
    assert build_dataset([roll(2, True)], TOK, CFG).advantage is None
    with pytest.raises(ValueError, match="some episodes carry an advantage"):
        build_dataset([a, roll(2, True)], TOK, CFG)


def test_balanced_advantages_give_every_episode_its_advantage_whatever_its_length():
    from sentinel.learn import balanced_advantage

    start = [dataclasses.replace(roll(0, True, T=4), advantage=0.5),
             dataclasses.replace(roll(1, False, T=12), advantage=-0.5)]
    data = build_dataset(start, TOK, CFG)
    assert data.episode.tolist() == [0] * 4 + [1] * 12
    w = balanced_advantage(data.advantage, data.episode)
    assert float(w.sum()) == pytest.approx(0.0, abs=1e-6)          # the short success balances the long failure
    assert float(w[:4].sum()) == pytest.approx(0.5 * 16 / 2) and float(w[4:].sum()) == pytest.approx(-0.5 * 16 / 2)
    assert float(data.advantage.sum()) < 0                         # unbalanced, the failure would dominate
    dec = build_dataset(start, TOK, CFG, rows="decisions")
    assert float(balanced_advantage(dec.advantage, dec.episode).sum()) == pytest.approx(0.0, abs=1e-6)


def test_fpo_pulls_successes_in_pushes_failures_away_and_stops_at_the_clip(tmp_path):
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    save_base(policy, tmp_path / "ck")
    good = [dataclasses.replace(roll(i, True), advantage=0.5) for i in range(3)]
    bad = [dataclasses.replace(roll(10 + i, False), advantage=-0.5) for i in range(3)]
    lora = LoraConfig(r=4, scope="action")
    with pytest.raises(ValueError, match="objective 'fpo'"):        # failures are never imitated
        train_online_adapter(tmp_path / "ck", good + bad, lora, TrainConfig(steps=1), beta=0.0, progress=None)
    with pytest.raises(ValueError, match="needs an advantage on every episode"):
        train_online_adapter(tmp_path / "ck", [roll(1, True)], lora, TrainConfig(steps=1), 0.0, progress=None,
                             objective="fpo")
    model, _ = train_online_adapter(tmp_path / "ck", good + bad, lora, TrainConfig(steps=200, batch_size=36, lr=3e-3,
                                    log_every=50), beta=0.0, progress=None, objective="fpo", clip=0.2, draws=4)
    core = model.get_base_model()
    data = build_dataset(good + bad, TOK, CFG)
    rows = ContextRows(core, data)
    with torch.no_grad():
        loss = FPOLoss(model, rows, data.advantage, clip=0.2, draws=4, seed=0)  # old = W_deploy, new = trained
        fresh = SentinelPolicy(CFG, TOK)
        fresh.load_state_dict(policy.state_dict())
        old_rows = ContextRows(fresh.eval(), data)
        FPOLoss(fresh, old_rows, data.advantage, clip=0.2, draws=4, seed=0)
        l_old, l_new = old_rows.extra["l_old"], rows.extra["l_old"]
    succ, fail = data.advantage > 0, data.advantage < 0
    assert l_new[succ].mean() < l_old[succ].mean()                # successes: more likely under the new model
    assert l_new[fail].mean() > l_old[fail].mean()                # failures: less likely
    ratio = torch.exp(l_old - l_new)
    assert ratio[fail].max() < 1 < ratio[succ].min()

    # outside the clip range, in the advantage's direction, a row gives no gradient at all
    params = [p for p in model.parameters() if p.requires_grad]
    one = fail.nonzero().flatten()[:1]
    batch = {k: v[one] for k, v in {"ctx": rows.ctx, "actions": data.actions, "action_mask": data.action_mask,
                                    **rows.extra}.items()}
    with torch.no_grad():
        here = loss(batch)[1]["flow_loss"]                         # the row's loss under the trained model
    for shift, flat in ((-1.0, True), (0.0, False)):             # ratio e^-1 (clipped, A < 0) vs 1 (free)
        obj, m = loss(dict(batch, l_old=torch.full_like(batch["l_old"], here + shift)))
        grads = torch.autograd.grad(obj, params, allow_unused=True)
        norm = sum(float(g.abs().sum()) for g in grads if g is not None)
        assert (norm == 0.0) == flat, (shift, norm, m)
        assert m["clip_fraction"] == float(flat)


def test_the_advantage_strategy_needs_the_action_scope():
    with pytest.raises(ValidationError, match="lora.scope='all'"):
        LoopConfig(collect={**NO_LABELS, "strategy": "advantage", "hindsight": 0}, train={"context_anchor": 0.0})
    with pytest.raises(ValidationError, match="state_labels .* strategy='advantage'"):  # the default labels its own
        LoopConfig(collect={"strategy": "advantage", "hindsight": 0}, lora={"scope": "action"})
    cfg = loop_config("default", {**ARM_CHANGES["advantage"]})  # the ablation's arm
    assert cfg.lora.scope == "action" and cfg.collect.strategy == "advantage"


def test_the_train_task_trains_fpo_on_a_saved_advantage_dataset(tmp_path, monkeypatch, sqlite_uri):
    """The flow's path: adapt.training_objective -> tasks.train_adapter -> learn (no Prefect run)."""
    from flows import tasks
    from sentinel import roundlog
    from sentinel.secl import adapt

    torch.manual_seed(0)
    save_base(SentinelPolicy(CFG, TOK).eval(), tmp_path / "ck")
    rolls = advantage_rollouts([[roll(0, True), roll(1, False)], [roll(2, False), roll(3, True)]], budget=10)
    path = save_rollouts(rolls, tmp_path / "d.npz")
    cfg = LoopConfig(collect={**NO_LABELS, "strategy": "advantage", "clip": 0.3, "draws": 2, "hindsight": 0},
                     lora={"scope": "action"}, train={"context_anchor": 0.0})
    objective = adapt.training_objective(cfg)
    assert objective == {"objective": "fpo", "clip": 0.3, "draws": 2}
    assert adapt.training_objective(LoopConfig()) is None
    seen: dict[str, float] = {}
    monkeypatch.setattr(roundlog, "train_logger", lambda *a, **k: (lambda metrics, step: seen.update(metrics)))
    out = tasks.train_adapter.fn(str(tmp_path / "ck"), "d", str(path), "dd",
                                 LoraConfig(r=4, scope="action").model_dump(),
                                 TrainConfig(steps=4, batch_size=8, log_every=2).model_dump(), 0.0, "code",
                                 str(tmp_path / "out"), "run", sqlite_uri(tmp_path), "decisions", objective)
    assert Path(out["online_dir"]).is_dir()
    assert {"fpo_objective", "ratio", "clip_fraction"} <= set(seen)
