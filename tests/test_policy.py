"""Model, data and training invariants on fake inputs (no simulator)."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from envs.thoughts import ERROR, INITIAL, NEW_SUBTASK, NORMAL, Memory, plan_thought, subtask_thought
from sentinel import adapters
from sentinel.checkpoint import load_base, load_deployed, save_base
from sentinel.config import LoraConfig, PolicyConfig, TrainConfig
from sentinel.controller import SentinelController
from sentinel.data import build_dataset, vocabulary_texts
from sentinel.learn import lora_spec
from sentinel.policy import ACTION_DIM, STATE_DIM, SentinelPolicy, fake_batch
from sentinel.tokenizer import EOS, PAD, Tokenizer
from sentinel.train import train

CFG = PolicyConfig(d_model=32, n_layers=1, n_heads=2, expert_hidden=64, expert_layers=1, chunk=4, execute=2,
                   flow_steps=3, memory_len=24, thought_len=16)
PLAN = ["reach", "grasp cube", "carry cube"]
TOK = Tokenizer.from_texts(["pick up the cube", "push the cube", plan_thought(PLAN)])


class Ep:
    def __init__(self, T: int, instruction: str = "push the cube", seed: int = 0):
        rng = np.random.default_rng(seed)
        self.obs = rng.normal(size=(T + 1, STATE_DIM)).astype(np.float32)
        self.actions = rng.uniform(-1, 1, size=(T, ACTION_DIM)).astype(np.float32)
        self.instruction = instruction


class LabelledEp(Ep):
    """An EC-Gen-like episode: Initial, Normal, New-subtask, Normal."""

    def __init__(self, seed: int = 0):
        super().__init__(6, "pick up the cube", seed)
        self.status = np.array([INITIAL, NORMAL, NEW_SUBTASK, NORMAL, ERROR, NORMAL], np.int8)
        self.thoughts = (plan_thought(PLAN), None, subtask_thought("grasp cube"), None,
                         "plan : reach ; carry cube now : reach reflect : missed the cube", None)
        self.action_mask = np.array([1, 1, 1, 1, 0, 1], np.float32)


@pytest.mark.parametrize("monitor", ["expert", "token"])
def test_forward_and_sample_shapes(monitor):
    torch.manual_seed(0)
    cfg = CFG.model_copy(update={"monitor": monitor})
    policy = SentinelPolicy(cfg, TOK)
    loss, info = policy(fake_batch(cfg, TOK, b=5))
    assert loss.ndim == 0 and torch.isfinite(loss)
    assert {"flow_loss", "monitor_loss", "thought_loss"} <= set(info)
    loss.backward()
    assert all(p.grad is not None for n, p in policy.named_parameters() if n.startswith("monitor."))
    chunk = policy.sample(torch.randn(3, STATE_DIM), TOK.batch(["push the cube"] * 3))
    assert chunk.shape == (3, cfg.chunk, ACTION_DIM) and chunk.abs().max() <= 1.0
    _, context = policy.encode(torch.randn(3, STATE_DIM), policy.prefix_tokens(
        TOK.batch(["push the cube"] * 3), torch.full((3, cfg.memory_len), PAD)))
    assert policy.status_logits(context).shape == (3, 4)


def test_loss_is_l_dcot_with_lambda():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK)
    b = fake_batch(CFG, TOK, b=8)
    torch.manual_seed(1)
    loss, info = policy(b)
    expected = info["flow_loss"] + CFG.reason_weight * (info["monitor_loss"] + info["thought_loss"])
    assert np.isclose(float(loss.detach()), expected, rtol=1e-5, atol=1e-6)  # float32 sums of O(1) terms


def test_unsupervised_rows_train_only_the_action_loss():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK)
    b = fake_batch(CFG, TOK, b=4)
    b["supervised"] = torch.zeros(4)
    loss, info = policy(b)
    assert "monitor_loss" not in info and np.isclose(float(loss.detach()), info["flow_loss"])


def test_dataset_labels_memories_and_erroneous_action_mask():
    ep = LabelledEp()
    tok = Tokenizer.from_texts(["pick up the cube"] + vocabulary_texts([ep]))
    ds = build_dataset([ep], tok, CFG)
    assert ds.status.tolist() == ep.status.tolist()
    assert ds.supervised.tolist() == [1.0] * 6
    plan_mem = tok.fixed(Memory(tuple(PLAN), PLAN[0]).render(), CFG.memory_len)
    assert torch.equal(ds.memories[ds.mem_in[0]], torch.full((CFG.memory_len,), PAD))  # M_{-1} is empty
    assert torch.equal(ds.memories[ds.mem_out[0]], plan_mem)
    assert ds.mem_in[1] == ds.mem_out[0] == ds.mem_out[1]  # Normal: memory unchanged
    after_update = tok.decode(ds.memories[ds.mem_out[2]])
    assert after_update.endswith("now : grasp cube") and after_update.startswith("plan : reach ;")
    assert "reflect : missed the cube" in tok.decode(ds.memories[ds.mem_out[4]])
    assert ds.thought[1] == 0 and ds.thought[3] == 0  # no thought on Normal
    th = ds.thoughts[ds.thought[2]]
    assert th[(th != PAD).sum() - 1] == EOS
    # the erroneous action at step 4 is masked wherever it appears in a chunk
    assert ds.action_mask[4, 0] == 0 and ds.action_mask[3, 1] == 0 and ds.action_mask[2, 2] == 0


def test_padding_in_the_chunk_is_masked_out():
    ds = build_dataset([Ep(3)], TOK, CFG.model_copy(update={"chunk": 4}))
    assert len(ds) == 3
    assert ds.action_mask[2].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert torch.equal(ds.actions[0, :3], torch.from_numpy(Ep(3).actions))
    assert ds.supervised.tolist() == [0.0] * 3  # a plain demo has no status labels


def test_flow_loss_averages_only_unmasked_steps():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK)
    b = fake_batch(CFG, TOK, b=4)

    def loss_with(mask_row: list[float]) -> float:
        b["action_mask"] = torch.tensor(mask_row).expand(4, -1).clone()
        torch.manual_seed(1)  # same noise and flow times for every call
        return policy(b)[1]["flow_loss"]

    per_step = [loss_with([float(i == j) for j in range(CFG.chunk)]) for i in range(CFG.chunk)]
    # float32 means over different row subsets: a few ulps of O(1) losses on any BLAS
    assert np.isclose(loss_with([1, 1, 0, 0]), np.mean(per_step[:2]), rtol=1e-4, atol=1e-6)
    assert np.isclose(loss_with([1, 1, 1, 1]), np.mean(per_step), rtol=1e-4, atol=1e-6)


def _force_status(policy: SentinelPolicy, status: int) -> None:
    with torch.no_grad():
        policy.monitor.mhead2.weight.zero_()
        policy.monitor.mhead2.bias.fill_(-10.0)
        policy.monitor.mhead2.bias[status] = 10.0


def _controller(status: int, reasoning: str | None = None) -> SentinelController:
    """A reset controller over a fresh policy whose monitor always says `status`."""
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    _force_status(policy, status)
    ctl = SentinelController(policy, CFG, "push the cube", reasoning=reasoning)
    ctl.reset(0)
    return ctl


def test_normal_steps_leave_memory_untouched_and_generate_no_tokens():
    ctl = _controller(NORMAL)
    ctl.memories = [Memory(("a", "b"), "a")]
    for _ in range(6):
        ctl.act(torch.randn(1, STATE_DIM))
    assert ctl.calls == 3 and ctl.reasoning_calls == 0 and ctl.thought_tokens == 0 and ctl.log == []
    assert ctl.memories == [Memory(("a", "b"), "a")] and ctl.step_status == [NORMAL]


def test_a_non_normal_status_thinks_and_updates_memory():
    ctl = _controller(ERROR)
    ctl.act(torch.randn(1, STATE_DIM))
    assert ctl.reasoning_calls == 1 and ctl.thought_tokens > 0 and ctl.log[0].status == "error"
    never = SentinelController(ctl.policy, CFG, "push the cube", reasoning="never")
    never.reset(0)
    never.act(torch.randn(1, STATE_DIM))
    assert never.thought_tokens == 0 and never.step_status == [NORMAL]


@pytest.mark.parametrize("k", [0, 1, 3])
def test_a_stale_error_empties_the_memory_after_k_calls_that_left_it_unchanged(k):
    """A monitor stuck on Error whose thought restates the memory: with `stale_errors` k, the call
    after the k-th in a row that left the memory as it was starts from an empty memory (0: never).
    The thought re-plans from an empty memory ('now : reach'), else restates 'now : grasp cube'."""
    def run(stale: int) -> tuple[SentinelController, list[str], list[torch.Tensor]]:
        ctl = _controller(ERROR)
        ctl.stale_errors = stale
        plan, same = TOK.ids("now : reach"), TOK.ids("now : grasp cube")
        ctl.policy.generate_thought = lambda ctx, status, drafts=None, decoder=None: [
            plan if ctl.memories[0].empty else same] * len(status)
        mem, chunks = [], []
        for _ in range(8):
            chunks.append(ctl.call(torch.ones(1, STATE_DIM)))
            mem.append(ctl.memories[0].render())
        return ctl, mem, chunks

    ctl, mem, chunks = run(k)
    _, off, off_chunks = run(0)
    assert off == ["now : reach"] + ["now : grasp cube"] * 7  # off: the same stale memory to the end
    if k == 0:
        assert ctl.cleared == 0 and mem == off
    else:  # one call plans, one restates into a new memory, k leave it as it was; the next re-plans
        assert mem == ["now : reach" if i % (k + 2) == 0 else "now : grasp cube" for i in range(8)]
        assert ctl.cleared == 7 // (k + 2)
        assert [r.thought for r in ctl.log].count("(stale error: memory cleared)") == ctl.cleared
        assert all(torch.equal(a, b) for a, b in zip(chunks[:k + 2], off_chunks))  # the same until the re-plan
        assert not torch.equal(chunks[k + 2], off_chunks[k + 2])
    with pytest.raises(ValueError, match="stale_errors"):
        SentinelController(ctl.policy, CFG, "push the cube", stale_errors=-1)


def test_always_mode_thinks_at_every_step():
    ctl = _controller(NORMAL, reasoning="always")
    for _ in range(5):
        ctl.act(torch.randn(1, STATE_DIM))
    assert ctl.calls == 5 and ctl.reasoning_calls == 5 and ctl.memories == [Memory()]


def test_controller_is_reproducible_per_seed():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    ctl = SentinelController(policy, CFG, "push the cube")
    s = torch.randn(1, STATE_DIM)
    ctl.reset(7)
    a = [ctl.act(s) for _ in range(4)]
    ctl.reset(7)
    b = [ctl.act(s) for _ in range(4)]
    ctl.reset(8)
    c = ctl.act(s)
    assert all(torch.equal(x, y) for x, y in zip(a, b))
    assert not torch.equal(a[0], c)


def test_train_two_steps_then_resume_to_four(tmp_path):
    torch.manual_seed(0)
    eps = [LabelledEp(seed=i) for i in range(3)]
    tok = Tokenizer.from_texts(["pick up the cube"] + vocabulary_texts(eps))
    data = build_dataset(eps, tok, CFG)
    policy = SentinelPolicy(CFG, tok)
    ck = tmp_path / "train.pt"
    logged: list[int] = []
    train(policy, data, TrainConfig(steps=2, batch_size=8, log_every=1), ckpt_path=ck,
          log_fn=lambda m, s: logged.append(s), progress=None)
    after2 = {k: v.clone() for k, v in policy.state_dict().items()}
    train(policy, data, TrainConfig(steps=4, batch_size=8, log_every=1), ckpt_path=ck,
          log_fn=lambda m, s: logged.append(s), progress=None)
    assert logged == [1, 2, 3, 4]  # resumed at step 3, not from scratch
    assert torch.load(ck, weights_only=False)["step"] == 4
    assert any(not torch.equal(after2[k], v) for k, v in policy.state_dict().items())


def test_lora_targets_match_the_policy_and_start_at_zero(tmp_path):
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    save_base(policy, tmp_path / "ck")
    b = fake_batch(CFG, TOK)
    prefix = policy.prefix_tokens(b["instr"], b["mem_in"])
    feats0, _ = policy.encode(b["state"], prefix)
    peft_model = adapters.attach(load_base(tmp_path / "ck"), lora_spec(LoraConfig(r=4, scope="all")))
    adapted = {n.split("base_model.model.", 1)[1].split(".lora_A")[0]
               for n, _ in peft_model.named_parameters() if "lora_A" in n}
    linear_names = {n for n, m in policy.named_modules()
                    if isinstance(m, torch.nn.Linear) and n.split(".")[0] in ("encoder", "expert")}
    assert adapted == linear_names  # every linear layer of encoder and action expert is adapted
    core = peft_model.get_base_model()
    assert torch.equal(core.encode(b["state"], prefix)[0], feats0)


def test_deployed_checkpoint_round_trip(tmp_path):
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    policy.set_normalisation(torch.randn(50, STATE_DIM) * 3 + 1)
    save_base(policy, tmp_path / "ck")
    loaded = load_deployed(tmp_path / "ck")
    g1, g2 = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    s, i = torch.randn(2, STATE_DIM), TOK.batch(["push the cube"] * 2)
    assert torch.equal(policy.sample(s, i, g1), loaded.sample(s, i, g2))


def test_per_step_action_mask_of_an_episode_is_kept():
    ep = Ep(4)
    ep.action_mask = np.array([1, 0, 1, 1], np.float32)  # e.g. an injected erroneous action at step 1
    ds = build_dataset([ep], TOK, CFG.model_copy(update={"chunk": 2}))
    assert ds.action_mask.tolist() == [[1, 0], [0, 1], [1, 1], [1, 0]]


@pytest.mark.parametrize("nq", [4, 40])  # 4: the grouped layout is used; 40: the per-row layout
def test_grouped_attention_equals_per_row_attention(nq):
    from sentinel.attention import Prefix, grouped_attention

    torch.manual_seed(0)
    U, B, H, P, nk, dh = 3, 7, 2, 5, 6, 8
    pad = torch.zeros(U, P, dtype=torch.bool)
    pad[1, 3:] = True
    prefix = Prefix(torch.randn(U, H, P, dh), torch.randn(U, H, P, dh), pad)
    inverse = torch.tensor([0, 2, 2, 1, 0, 2, 1])
    q, k, v = torch.randn(B, H, nq, dh), torch.randn(B, H, nk, dh), torch.randn(B, H, nk, dh)
    mask = torch.rand(nq, nk) > 0.3
    mask[:, 0] = True
    out = grouped_attention(q, k, v, mask, prefix, inverse)
    for i in range(B):
        u = int(inverse[i])
        keys, vals = torch.cat([prefix.k[u], k[i]], 1), torch.cat([prefix.v[u], v[i]], 1)
        allowed = torch.cat([(~pad[u]).expand(nq, -1), mask], 1)
        ref = torch.nn.functional.scaled_dot_product_attention(q[i:i + 1], keys[None], vals[None], attn_mask=allowed)
        assert torch.allclose(out[i], ref[0], atol=1e-5)


def test_split_attention_of_training_equals_per_row_attention_in_values_and_gradients():
    from sentinel.attention import Prefix, grouped_attention

    torch.manual_seed(0)
    U, B, H, P, nq, dh = 3, 7, 2, 5, 4, 8
    pad = torch.zeros(U, P, dtype=torch.bool)
    pad[1, 3:] = True
    leaves = [torch.randn(U, H, P, dh), torch.randn(U, H, P, dh), torch.randn(B, H, nq, dh),
              torch.randn(B, H, nq, dh), torch.randn(B, H, nq, dh)]
    inverse = torch.tensor([0, 2, 2, 1, 0, 2, 1])
    grad_out = torch.randn(B, H, nq, dh)

    def run(split: bool):
        pk, pv, q, k, v = (t.clone().requires_grad_() for t in leaves)
        if split:  # gradients flow, every own key allowed: the split layout
            out = grouped_attention(q, k, v, None, Prefix(pk, pv, pad), inverse)
        else:
            out = torch.cat([torch.nn.functional.scaled_dot_product_attention(
                q[i:i + 1], torch.cat([pk[u], k[i]], 1)[None], torch.cat([pv[u], v[i]], 1)[None],
                attn_mask=torch.cat([~pad[u], torch.ones(nq, dtype=torch.bool)])[None, None])
                for i, u in enumerate(inverse.tolist())])
        out.backward(grad_out)
        return out.detach(), [t.grad for t in (pk, pv, q, k, v)]

    (out, grads), (ref, ref_grads) = run(True), run(False)
    assert torch.allclose(out, ref, atol=1e-5)
    for g, r in zip(grads, ref_grads):
        assert torch.allclose(g, r, atol=1e-5)
    assert grads[1][1, :, 3:].abs().max() == 0  # padded prefix positions get no gradient


def test_pyfunc_runs_one_algorithm_1_call_and_returns_the_memory(tmp_path):
    import pandas as pd

    from sentinel.pyfunc import SentinelPyfunc

    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    _force_status(policy, INITIAL)
    save_base(policy, tmp_path / "ck")
    model = SentinelPyfunc()
    model.load_context(type("Ctx", (), {"artifacts": {"checkpoint": str(tmp_path / "ck")}})())
    out = model.predict(None, pd.DataFrame({"state": [np.zeros(STATE_DIM, np.float32)] * 2,
                                            "instruction": ["push the cube"] * 2, "memory": ["", "now : reach"]}))
    assert list(out.columns) == ["actions", "status", "thought", "memory"]
    assert out["status"].tolist() == ["initial", "initial"]
    assert len(out["actions"][0]) == CFG.chunk * ACTION_DIM


@pytest.mark.parametrize("monitor", ["expert", "token"])
def test_generated_thought_is_what_teacher_forcing_predicts(monitor):
    """The cached one-token-at-a-time decoder agrees with a full causal pass over its output."""
    torch.manual_seed(0)
    cfg = CFG.model_copy(update={"monitor": monitor})
    policy = SentinelPolicy(cfg, TOK).eval()
    with torch.no_grad():
        policy.lm_head.bias[EOS] = -5.0  # long thoughts, so many decode steps are compared
    mem = torch.stack([TOK.fixed("now : grasp cube", cfg.memory_len), torch.full((cfg.memory_len,), PAD)])
    _, context = policy.encode(torch.randn(2, STATE_DIM), policy.prefix_tokens(TOK.batch(["push the cube"] * 2), mem))
    status = torch.tensor([INITIAL, ERROR])
    ids = policy.generate_thought(context, status)
    for r in range(2):
        start = policy.thought_start(status[r:r + 1])
        seq = torch.cat([start, torch.tensor([ids[r]], dtype=torch.long)], 1)
        h, _ = policy.encoder.thoughts(seq, [c.rows(torch.tensor([r])) for c in context])
        pred = policy.lm_head(h[0, start.shape[1] - 1:-1]).argmax(-1)
        assert len(ids[r]) > 3 and pred.tolist() == ids[r]


@pytest.mark.parametrize("monitor", ["expert", "token"])
def test_drafts_change_no_thought_and_a_confirmed_draft_decodes_nothing(monitor, monkeypatch):
    """Drafts (a guess per row, checked in one teacher-forced pass) give exactly the thoughts of
    decoding without them, whether the draft is right, wrong from some token on, too long, too
    short or absent; when every row's draft is right, no decode step runs."""
    from sentinel.policy import Block

    torch.manual_seed(0)
    cfg = CFG.model_copy(update={"monitor": monitor})
    policy = SentinelPolicy(cfg, TOK).eval()
    with torch.no_grad():
        policy.lm_head.bias[EOS] = -5.0  # long thoughts
    b = 5
    mem = torch.stack([TOK.fixed("now : grasp cube", cfg.memory_len)] + [torch.full((cfg.memory_len,), PAD)] * (b - 1))
    _, context = policy.encode(torch.randn(b, STATE_DIM), policy.prefix_tokens(TOK.batch(["push the cube"] * b), mem))
    status = torch.tensor([INITIAL, ERROR, INITIAL, ERROR, INITIAL])
    plain = policy.generate_thought(context, status)
    assert all(len(t) > 4 for t in plain)
    wrong = [t[:3] + [(t[3] + 1) % len(TOK.vocab)] + t[4:] for t in plain]
    drafts = [plain[0], wrong[1], plain[2] + plain[2][:2], plain[3][:2], None]  # right, wrong, long, short, none
    assert policy.generate_thought(context, status, drafts) == plain
    calls = []
    real = Block.decode
    monkeypatch.setattr(Block, "decode", lambda self, *a: calls.append(1) or real(self, *a))
    assert policy.generate_thought(context, status, plain) == plain
    assert calls == []
    assert policy.generate_thought(context, status, wrong) == plain
    assert calls  # the wrong tokens are decoded again


def test_controller_thoughts_and_actions_are_the_same_with_and_without_drafts():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    _force_status(policy, ERROR)  # every call thinks, and reuses the row's last Error thought as a draft
    states = torch.randn(16, 3, STATE_DIM, generator=torch.Generator().manual_seed(2))
    runs = []
    for drafts in (True, False):
        ctl = SentinelController(policy, CFG, "push the cube", drafts=drafts)
        ctl.reset([5, 6, 7])
        acts = [ctl.act(states[t]) for t in range(16)]
        log = [(x.env, x.thought) for x in ctl.log]
        ctl.reset([8, 9])  # the next episodes start from the drafts of the last ones (shared_drafts)
        acts += [ctl.act(states[t, :2]) for t in range(8)]
        runs.append((torch.cat(acts), log + [(x.env, x.thought) for x in ctl.log], dict(ctl.shared_drafts)))
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1] and len(runs[0][1]) >= 9
    assert runs[0][2]  # the second episodes started from the first ones' thoughts as drafts


def test_only_rows_whose_memory_changed_are_re_encoded_with_the_same_actions():
    """A thought that leaves its row's memory as it was (a repeated plan) skips that row's
    re-encode; actions and thoughts equal re-encoding every row after every thought."""
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    _force_status(policy, INITIAL)  # every call plans: the first plan replaces the memory, repeats keep it
    states = torch.randn(16, 3, STATE_DIM, generator=torch.Generator().manual_seed(3))
    runs = []
    for full in (False, True):
        ctl = SentinelController(policy, CFG, "push the cube")
        ctl.full_reencode = full
        ctl.reset([5, 6, 7])
        ctl.memories = [Memory(("a", "b"), "a"), Memory(), Memory(now="b")]
        runs.append((torch.stack([ctl.act(states[t]) for t in range(16)]), [(x.env, x.thought) for x in ctl.log],
                     ctl.reencoded_rows, ctl.thinking_rows))
    assert torch.equal(runs[0][0], runs[1][0])
    assert runs[0][1] == runs[1][1]
    assert runs[1][2] == runs[1][3]                 # the reference re-encodes every thinking row
    assert 0 < runs[0][2] < runs[0][3]              # the first plan changes the memory, repeats do not


def test_controller_rows_are_independent_of_their_batch():
    """A row's actions and thoughts are the same alone or batched with rows that hold other
    memories, and rows may leave the batch (finished episodes)."""
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    _force_status(policy, ERROR)  # every call thinks
    gen = torch.Generator().manual_seed(1)
    states = torch.randn(12, 6, STATE_DIM, generator=gen)  # (step, row, 32)
    seeds = [11, 12, 13, 14, 15, 16]
    start = [Memory(("a", "b"), "a"), Memory(), Memory(("grasp",), "grasp", "reach lower"), Memory(), Memory(now="b"),
             Memory(("a", "b", "c"), "c")]  # prefixes of different lengths in one batch
    batched = SentinelController(policy, CFG, "push the cube")
    batched.reset(seeds)
    batched.memories = list(start)
    rows = torch.arange(6)
    got: dict[int, list[torch.Tensor]] = {r: [] for r in range(6)}
    for t in range(12):
        if t == 5:
            rows = torch.tensor([0, 2, 3, 5])  # rows 1 and 4 finished
        for r, a in zip(rows.tolist(), batched.act(states[t, rows], rows)):
            got[r].append(a)
    assert batched.thinking_rows > 6
    for r in range(6):
        alone = SentinelController(policy, CFG, "push the cube")
        alone.reset(seeds[r])
        alone.memories = [start[r]]
        mine = [alone.act(states[t, r:r + 1])[0] for t in range(len(got[r]))]
        assert torch.equal(torch.stack(mine), torch.stack(got[r])), r
        assert [x.thought for x in alone.log] == [x.thought for x in batched.log if x.env == r]


class OwnEp(Ep):
    """A SECL rollout: the policy's own statuses and memories, no labels."""

    self_labelled = True

    def __init__(self, T: int = 9, seed: int = 0):
        super().__init__(T, "pick up the cube", seed)
        self.status = np.array([INITIAL] + [NORMAL] * (T - 1), np.int8)
        self.step_memory = tuple(["now : reach"] * T)


def test_decision_rows_keep_one_row_per_policy_call_with_its_own_sample():
    every, dec = build_dataset([OwnEp(9)], TOK, CFG), build_dataset([OwnEp(9)], TOK, CFG, rows="decisions")
    assert len(every) == 9 and len(dec) == 5                      # steps 0, 2, 4, 6, 8 (execute = 2)
    assert torch.equal(dec.state, every.state[::2])
    assert torch.equal(dec.actions, every.actions[::2])
    assert dec.action_mask[:, CFG.execute:].sum() == 0           # what the next sample chose is masked
    assert torch.equal(dec.action_mask[:, :CFG.execute], every.action_mask[::2, :CFG.execute])
    with pytest.raises(ValueError, match="'chunks'"):
        build_dataset([OwnEp(9)], TOK, CFG, rows="chunks")


def test_action_scope_adapts_only_the_action_expert_and_keeps_status_and_thoughts(tmp_path):
    from sentinel.learn import ActionLoss, ContextRows, train_online_adapter

    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    save_base(policy, tmp_path / "ck")
    lora = LoraConfig(r=4, scope="action")
    assert set(lora_spec(lora, policy).target_modules) == {
        n for n, m in policy.named_modules() if isinstance(m, torch.nn.Linear) and n.startswith("expert.")}
    with pytest.raises(ValueError, match="none of \\['qkv'\\]"):
        lora_spec(LoraConfig(target_modules=["qkv"], scope="action"), policy)

    eps = [OwnEp(9, seed=i) for i in range(3)]
    model, _ = train_online_adapter(tmp_path / "ck", eps, lora, TrainConfig(steps=30, batch_size=16, lr=1e-2,
                                                                            log_every=10), beta=0.5, progress=None)
    core = model.get_base_model()
    b = fake_batch(CFG, TOK)
    prefix = policy.prefix_tokens(b["instr"], b["mem_in"])
    with torch.no_grad():
        f0, c0 = policy.encode(b["state"], prefix)
        f1, c1 = core.encode(b["state"], prefix)
        assert torch.equal(f0, f1) and torch.equal(policy.status_logits(c0), core.status_logits(c1))
        s = torch.tensor([INITIAL, ERROR])
        assert policy.generate_thought([c.rows(torch.arange(2)) for c in c0], s) == \
            core.generate_thought([c.rows(torch.arange(2)) for c in c1], s)
        x = torch.randn(4, CFG.chunk, ACTION_DIM)
        assert not torch.allclose(policy.integrate(policy.act_context(f0, b["status"]), x),
                                  core.integrate(core.act_context(f1, b["status"]), x))
        # the precomputed context gives the same flow loss as the full forward on the same rows
        data = build_dataset(eps, TOK, CFG)
        rows = ContextRows(core, data)
        torch.manual_seed(5)
        fast, _ = ActionLoss(model)({"ctx": rows.ctx, "actions": data.actions, "action_mask": data.action_mask})
        torch.manual_seed(5)
        full = core.flow_loss(core.act_context(core.encode(data.state, core.prefix_tokens(
            data.instr, data.memories[data.mem_out]))[0], data.status), data.actions, data.action_mask)
        assert torch.allclose(fast, full, atol=1e-6)


def test_action_scope_finds_the_action_layers_in_a_later_round(tmp_path):
    """Round 2+: the deployed checkpoint has an offline adapter, so its layers are LoRA-wrapped."""
    from sentinel.checkpoint import load_for_training
    from sentinel.learn import fuse_into_checkpoint, train_online_adapter

    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    save_base(policy, tmp_path / "ck")
    lora, steps = LoraConfig(r=4, scope="action"), TrainConfig(steps=5, batch_size=8, log_every=5)
    eps = [OwnEp(9, seed=i) for i in range(2)]
    model, _ = train_online_adapter(tmp_path / "ck", eps, lora, steps, beta=0.5, progress=None)
    r1, _ = fuse_into_checkpoint(tmp_path / "ck", model, 0.5, None, tmp_path / "r1", 1)
    wrapped = load_for_training(r1)
    expected = {n for n, m in policy.named_modules() if isinstance(m, torch.nn.Linear) and n.startswith("expert.")}
    assert set(lora_spec(lora, wrapped.get_base_model()).target_modules) == expected
    model2, _ = train_online_adapter(r1, eps, lora, steps, beta=0.5, progress=None)   # round 2 trains
    assert {n.split("base_model.model.", 1)[1].split(".lora_A")[0] for n, p in model2.named_parameters()
            if p.requires_grad and "lora_A" in n} == expected


def test_reasoner_alpha_fuses_the_layers_outside_the_action_expert_at_their_own_alpha(tmp_path):
    """`secl.reasoner_alpha`: the encoder, monitor and thought head's adapters enter at 1 - reasoner_alpha,
    the action expert's at 1 - alpha; the fused model's reasoner equals the fusion at reasoner_alpha."""
    from sentinel.checkpoint import load_for_training
    from sentinel.learn import fuse_into_checkpoint, load_with_online, reasoner_layers, train_online_adapter

    torch.manual_seed(0)
    save_base(SentinelPolicy(CFG, TOK).eval(), tmp_path / "ck")
    lora, steps = LoraConfig(r=4, scope="all"), TrainConfig(steps=3, batch_size=8, log_every=3)
    model, _ = train_online_adapter(tmp_path / "ck", [OwnEp(9, seed=i) for i in range(2)], lora, steps, beta=0.0,
                                    progress=None)
    adapters.save_adapter(model, adapters.ONLINE, tmp_path / "online")
    on = adapters.dense_deltas(model, adapters.ONLINE)
    names = reasoner_layers(model)
    assert names and all(not n.startswith("expert.") for n in names) and len(names) < len(on)
    _, report = fuse_into_checkpoint(tmp_path / "ck", load_with_online(tmp_path / "ck", tmp_path / "online"), 0.5,
                                     None, tmp_path / "r1", 1, "residual", reasoner_alpha=0.0)
    assert set(report.layer_alpha) == set(names) and report.max_abs_deviation < 1e-5
    fused = adapters.dense_deltas(load_for_training(tmp_path / "r1"), adapters.OFFLINE)
    for n, d in on.items():
        weight = 1.0 if n in names else 0.5
        assert torch.allclose(fused[n], weight * d, atol=1e-5), n


def test_the_second_order_solvers_integrate_the_same_flow_closer_than_euler_at_equal_evaluations():
    """`rollout.solver`: midpoint and Heun at 2 steps (4 evaluations) land nearer the flow's exact
    end (Euler at 400 steps) than Euler at 4 steps; the merged-input fast path and the generic path
    (a LoRA-wrapped input layer) integrate the same function; Euler is the training schedule."""
    from sentinel.policy import SOLVER_EVALUATIONS, ActionExpert

    torch.manual_seed(0)
    expert = ActionExpert(CFG).double()
    ctx = torch.randn(16, CFG.d_model, dtype=torch.float64)
    x0 = torch.randn(16, CFG.chunk, ACTION_DIM, dtype=torch.float64)
    exact = expert.integrate(ctx, x0, 400)
    err = {s: float((expert.integrate(ctx, x0, 4 // SOLVER_EVALUATIONS[s], s) - exact).abs().max())
           for s in SOLVER_EVALUATIONS}
    assert err["midpoint"] < err["euler"] and err["heun"] < err["euler"], err

    class Wrapped(torch.nn.Module):  # what a LoRA wrapper looks like to `integrate`: not a plain Linear
        def __init__(self, inner):
            super().__init__()
            self.inner = inner

        def forward(self, h):
            return self.inner(h)

    generic = ActionExpert(CFG).double()
    generic.load_state_dict(expert.state_dict())
    generic.inp = Wrapped(generic.inp)
    for s in SOLVER_EVALUATIONS:
        assert torch.allclose(generic.integrate(ctx, x0, 3, s), expert.integrate(ctx, x0, 3, s), atol=1e-12), s
    with pytest.raises(ValueError, match="solver must be one of"):
        expert.integrate(ctx, x0, 3, "rk4")
