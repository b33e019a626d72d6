"""`collect.state_labels`, `collect.reasoner_failures`, `train.context_anchor`: the policy's own rollouts
labelled from their states train the reasoner, failures for the reasoner alone, and an anchor that keeps
the action expert's input in place (no simulator)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.ecgen import TASK_PLANS
from envs.observation import LAYOUT
from envs.thoughts import INITIAL, NEW_SUBTASK, NORMAL, plan_thought
from sentinel import workers
from sentinel.checkpoint import load_for_training, save_base
from sentinel.config import AdapterTrainConfig, CollectConfig, LoraConfig, loop_config
from sentinel.data import build_dataset
from sentinel.learn import ContextRows, train_online_adapter
from sentinel.policy import SentinelPolicy, core_policy
from sentinel.rollout import Rollout
from sentinel.tokenizer import Tokenizer
from tests.test_policy import CFG, TOK

STALE = "plan : reach above cube a ; lift now : move above cube b"


def stack_rollout(seed: int, success: bool, T: int = 12) -> Rollout:
    """Cube A carried to above cube B, then held aligned 3 cm above its place-on point."""
    rng = np.random.default_rng(seed)
    obs = np.zeros((T + 1, 32), np.float32)
    obs[:, LAYOUT["is_grasped"]] = 1.0
    obs[:, LAYOUT["cube_half_size"]], obs[:, LAYOUT["goal_tolerance"]] = 0.02, 0.033
    obs[:, LAYOUT["target_minus_object"]] = (0.002, 0.0, -0.03)
    obs[: T // 2, LAYOUT["target_minus_object"]] = (0.08, 0.0, -0.05)   # first half: still moving above cube B
    obs[:, LAYOUT["tcp_pos"]] = rng.normal(size=3) * 0.01
    return Rollout("stack_nominal", "stack the red cube on the green cube", seed, seed, success, T, obs,
                   rng.uniform(-1, 1, (T, 4)).astype(np.float32), np.full(T, NORMAL, np.int8), tuple([STALE] * T), ())


def test_labelled_rollouts_carry_their_labels_through_the_dataset_file(tmp_path):
    own = stack_rollout(0, True)
    good = workers.state_labelled(own, "stack_cube", execute=4)
    bad = workers.state_labelled(stack_rollout(1, False), "stack_cube", execute=4, imitate=False)
    assert own.self_labelled and not good.self_labelled and not bad.self_labelled
    assert [int(s) for s in good.status[::4]] == [INITIAL, NEW_SUBTASK, NEW_SUBTASK]
    assert good.label_thoughts[4] == "now : move above cube B" and good.label_thoughts[8] == "now : lower onto cube B"
    assert good.label_thoughts[9] is None and int(good.status[9]) == NORMAL
    assert bad.action_mask.sum() == 0 and good.action_mask is None
    back = workers.load_rollouts(workers.save_rollouts([own, good, bad], tmp_path / "d.npz"))
    assert back[0].label_thoughts is None and back[0].self_labelled
    assert back[1].label_thoughts == good.label_thoughts and np.array_equal(back[1].status, good.status)
    assert back[2].action_mask.sum() == 0
    with np.load(workers.save_rollouts([own], tmp_path / "own.npz")) as f:   # no labels: the file as before
        assert "label_thoughts" not in f.files
    stats = workers.CollectStats("stack_nominal", "multi_attempt", 3, 4, 2, 3, 0.5, 0, 0, 1.0, back)
    assert stats.reasoner_failures == 1


def test_labelled_rows_are_supervised_and_failures_train_no_action():
    good = workers.state_labelled(stack_rollout(0, True), "stack_cube", execute=CFG.execute)
    bad = workers.state_labelled(stack_rollout(1, False), "stack_cube", execute=CFG.execute, imitate=False)
    tok = Tokenizer.from_texts([good.instruction, plan_thought(TASK_PLANS["stack_cube"]),
                                *(t for t in good.label_thoughts if t)])
    data = build_dataset([stack_rollout(2, True), good, bad], tok, CFG, rows="decisions")
    per = len(data) // 3
    assert data.supervised[:per].sum() == 0 and bool((data.supervised[per:] == 1).all())
    assert data.action_mask[2 * per:].sum() == 0 and data.action_mask[per:2 * per, :CFG.execute].sum() > 0
    thoughts = [tok.decode(data.thoughts[data.thought[r]].tolist()) for r in range(per, 2 * per)]
    assert [t for t in thoughts if t.startswith("now")] == ["now : move above cube b", "now : lower onto cube b"]
    moved = [r for r in range(per, 2 * per) if int(data.status[r]) == NEW_SUBTASK]
    assert len(moved) == 2 and all(not torch.equal(data.mem_in[r], data.mem_out[r]) for r in moved)


def test_the_fields_are_refused_where_they_cannot_work():
    with pytest.raises(ValueError, match="collect.reasoner_failures .* needs collect.state_labels true"):
        CollectConfig(state_labels=False, reasoner_failures=4)
    with pytest.raises(ValueError, match="collect.state_labels .* strategy='expert'"):
        CollectConfig(strategy="expert", hindsight=0)  # the default's state labels name the field to turn off
    with pytest.raises(ValueError, match="collect.state_labels .* needs lora.scope 'all'.*action_only"):
        loop_config("default", ["lora.scope=action"])
    with pytest.raises(ValueError, match="train.context_anchor .* lora.scope='action'"):
        loop_config("default", ["lora.scope=action", "collect.state_labels=false", "collect.reasoner_failures=0"])
    cfg = loop_config("default")  # the default profile is the labelled, anchored round
    assert (cfg.collect.state_labels, cfg.collect.reasoner_failures, cfg.lora.scope, cfg.train.context_anchor) == (
        True, 24, "all", 10.0)


def drift_after(tmp_path, anchor: float) -> tuple[float, dict]:
    torch.manual_seed(0)
    save_base(SentinelPolicy(CFG, TOK).eval(), tmp_path / "ck")
    eps = [workers.state_labelled(stack_rollout(i, True), "stack_cube", execute=CFG.execute) for i in range(4)]
    cfg = AdapterTrainConfig(steps=40, batch_size=16, lr=1e-2, log_every=40, context_anchor=anchor)
    model, metrics = train_online_adapter(tmp_path / "ck", eps, LoraConfig(r=4, scope="all"), cfg, beta=0.0,
                                          progress=None, rows="decisions")
    data = build_dataset(eps, TOK, CFG, rows="decisions")
    before = ContextRows(core_policy(load_for_training(tmp_path / "ck")).eval(), data).ctx
    after = ContextRows(core_policy(model).eval(), data).ctx
    return float((after - before).pow(2).mean() / before.pow(2).mean()), metrics


def test_the_anchor_keeps_the_action_context_closer_to_the_deployed_models(tmp_path):
    free, m_free = drift_after(tmp_path / "free", 0.0)
    held, m_held = drift_after(tmp_path / "held", 1000.0)
    assert "context_drift" in m_held and "context_drift" not in m_free
    assert np.isfinite(m_held["thought_loss"])
    assert held < free / 4, (held, free)


def anchored_setup(tmp_path, encoder_rows: int | None, n: int = 16):
    """An anchored loss on a fresh online adapter (still 0: live contexts equal the cached ones), and a batch."""
    from sentinel import adapters
    from sentinel.learn import AnchoredLoss, AnchoredRows, lora_spec

    torch.manual_seed(0)
    save_base(SentinelPolicy(CFG, TOK).eval(), tmp_path / "ck")
    eps = [workers.state_labelled(stack_rollout(i, True), "stack_cube", execute=CFG.execute) for i in range(4)]
    model = load_for_training(tmp_path / "ck")
    model = adapters.attach(model, lora_spec(LoraConfig(r=4, scope="all"), model))
    core = core_policy(model)
    data = build_dataset(eps, TOK, CFG, rows="decisions")
    core.eval()
    rows = AnchoredRows(data, ContextRows(core, data).ctx)
    batch = rows.sample(n, torch.Generator().manual_seed(1), groups=4)
    return AnchoredLoss(model, 10.0, rows.scale, encoder_rows), model, batch


def test_encoder_rows_of_the_whole_batch_is_the_full_anchored_loss(tmp_path):
    full, _, batch = anchored_setup(tmp_path / "a", None)
    whole, _, _ = anchored_setup(tmp_path / "b", 16)
    torch.manual_seed(3)
    a, ma = full(batch)
    torch.manual_seed(3)
    b, mb = whole(batch)
    assert torch.equal(a, b) and ma == mb


def test_encoder_rows_run_only_those_rows_through_the_encoder_and_train_both_parts(tmp_path, monkeypatch):
    loss_fn, model, batch = anchored_setup(tmp_path, 4)
    core = core_policy(model)
    seen = []
    terms = core.loss_terms
    monkeypatch.setattr(core, "loss_terms", lambda b: seen.append(len(b["state"])) or terms(b))
    loss, metrics = loss_fn(batch)
    assert seen == [4]                                    # 4 of the 16 rows through the encoder
    assert metrics["context_drift"] == pytest.approx(0.0, abs=1e-10)  # those rows' cached contexts line up
    assert np.isfinite(metrics["flow_loss"]) and np.isfinite(float(loss.detach()))
    loss.backward()
    grads = {n: p.grad for n, p in model.named_parameters() if "lora_B" in n and p.requires_grad}
    moved = {n for n, g in grads.items() if g is not None and g.abs().sum() > 0}
    assert any("expert" in n for n in moved) and any("encoder" in n for n in moved)


def test_encoder_rows_are_refused_without_the_anchor_or_beyond_the_batch():
    with pytest.raises(ValueError, match="train.encoder_rows .* context_anchor > 0"):
        AdapterTrainConfig(encoder_rows=64, context_anchor=0.0)
    with pytest.raises(ValueError, match="train.encoder_rows must be at most train.batch_size \\(256\\), got 512"):
        AdapterTrainConfig(encoder_rows=512, context_anchor=10.0)
    assert AdapterTrainConfig(encoder_rows=64, context_anchor=10.0).encoder_rows == 64
