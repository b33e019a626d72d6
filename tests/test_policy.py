"""Model, data and training invariants on fake inputs (no simulator)."""
from __future__ import annotations

import numpy as np
import torch

from sentinel import adapters
from sentinel.checkpoint import load_base, load_deployed, save_base
from sentinel.config import LoraConfig, PolicyConfig, TrainConfig
from sentinel.data import build_dataset
from sentinel.learn import lora_spec
from sentinel.policy import ACTION_DIM, STATE_DIM, ChunkedController, SentinelPolicy, fake_batch
from sentinel.tokenizer import Tokenizer
from sentinel.train import train

CFG = PolicyConfig(d_model=32, n_layers=1, n_heads=2, expert_hidden=64, expert_layers=1, chunk=4, execute=2,
                   flow_steps=3)
TOK = Tokenizer.from_texts(["pick up the cube", "push the cube"])


class Ep:
    def __init__(self, T: int, instruction: str = "push the cube", seed: int = 0):
        rng = np.random.default_rng(seed)
        self.obs = rng.normal(size=(T + 1, STATE_DIM)).astype(np.float32)
        self.actions = rng.uniform(-1, 1, size=(T, ACTION_DIM)).astype(np.float32)
        self.instruction = instruction


def test_forward_and_sample_shapes():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK)
    loss, info = policy(fake_batch(CFG, TOK, b=5))
    assert loss.ndim == 0 and torch.isfinite(loss) and "flow_loss" in info
    chunk = policy.sample(torch.randn(3, STATE_DIM), TOK.batch(["push the cube"] * 3))
    assert chunk.shape == (3, CFG.chunk, ACTION_DIM)
    assert chunk.abs().max() <= 1.0


def test_padding_in_the_chunk_is_masked_out():
    ds = build_dataset([Ep(3)], TOK, chunk=4)
    assert len(ds) == 3
    # step 2 has one real action left, then three padded ones
    assert ds.action_mask[2].tolist() == [1.0, 0.0, 0.0, 0.0]
    assert torch.equal(ds.actions[0, :3], torch.from_numpy(Ep(3).actions))


def test_loss_averages_only_unmasked_steps():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK)
    b = fake_batch(CFG, TOK, b=4)

    def loss_with(mask_row: list[float]) -> float:
        b["action_mask"] = torch.tensor(mask_row).expand(4, -1).clone()
        torch.manual_seed(1)  # same noise and flow times for every call
        return float(policy(b)[0].detach())

    per_step = [loss_with([float(i == j) for j in range(CFG.chunk)]) for i in range(CFG.chunk)]
    assert np.isclose(loss_with([1, 1, 0, 0]), np.mean(per_step[:2]), rtol=1e-5)
    assert np.isclose(loss_with([1, 1, 1, 1]), np.mean(per_step), rtol=1e-5)


def test_controller_is_reproducible_per_seed():
    torch.manual_seed(0)
    policy = SentinelPolicy(CFG, TOK).eval()
    ctl = ChunkedController(policy, CFG, "push the cube")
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
    data = build_dataset([Ep(20, seed=i) for i in range(3)], TOK, CFG.chunk)
    policy = SentinelPolicy(CFG, TOK)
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
    ctx0 = policy.context(b["state"], b["instr"])
    peft_model = adapters.attach(load_base(tmp_path / "ck"), lora_spec(LoraConfig(r=4)))
    adapted = {n.split("base_model.model.", 1)[1].split(".lora_A")[0]
               for n, _ in peft_model.named_parameters() if "lora_A" in n}
    linear_names = {n for n, m in policy.named_modules() if isinstance(m, torch.nn.Linear)}
    assert adapted == linear_names  # every linear layer of encoder and action expert is adapted
    core = peft_model.get_base_model()
    assert torch.allclose(core.context(b["state"], b["instr"]), ctx0, atol=0, rtol=0)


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
    ds = build_dataset([ep], TOK, chunk=2)
    assert ds.action_mask.tolist() == [[1, 0], [0, 1], [1, 1], [1, 0]]
