"""Invariants of the OC-Adapter (sentinel/adapters.py) on a toy MLP, CPU only."""
from __future__ import annotations

import copy
import json

import pydantic
import pytest
import torch
from peft.tuners.lora import LoraLayer
from torch import nn

from sentinel import adapters
from sentinel.adapters import LoraSpec

# Adapter factors live in float32; dense checks run in float64. 1e-5 absolute on deltas of
# magnitude ~1-10 is ~100x the float32 rounding of a product of rank <= 12.
TOL = 1e-5


class ToyPolicy(nn.Module):
    """obs (6) -> enc (16) -> mid (16) -> head (3); enc and mid get adapters, head does not."""

    def __init__(self) -> None:
        super().__init__()
        self.enc, self.mid, self.head = nn.Linear(6, 16), nn.Linear(16, 16), nn.Linear(16, 3)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(torch.tanh(self.mid(torch.tanh(self.enc(x)))))


SPEC = LoraSpec(r=2, lora_alpha=4.0, target_modules=["enc", "mid"])


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


@pytest.fixture
def base() -> ToyPolicy:
    return ToyPolicy()


@pytest.fixture
def x() -> torch.Tensor:
    return torch.randn(8, 6)


def _pretend_trained(peft_model, adapter: str = adapters.ONLINE) -> None:
    """Give an adapter non-zero B (as training would), so deltas are not trivially zero."""
    with torch.no_grad():
        for name, param in peft_model.named_parameters():
            if f"lora_B.{adapter}." in name:
                param.normal_()


def _lora_weights(peft_model) -> dict[str, torch.Tensor]:
    return {n: p.detach().clone() for n, p in peft_model.named_parameters() if "lora_" in n}


def _with_offline(base: nn.Module, rounds: int = 1):
    """A model that went through `rounds` SECL rounds, each with a trained online adapter."""
    peft_model = adapters.attach(base, SPEC)
    for i in range(rounds):
        if i:
            adapters.add_online(peft_model, SPEC)
        _pretend_trained(peft_model)
        adapters.fuse(peft_model, alpha=0.9)
    return peft_model


def test_spec_errors_name_field_and_value() -> None:
    with pytest.raises(pydantic.ValidationError, match=r"(?s)r\n.*input_value=0"):
        LoraSpec(r=0, target_modules=["enc"])
    with pytest.raises(pydantic.ValidationError, match=r"(?s)dropout\n.*input_value=1\.0"):
        LoraSpec(target_modules=["enc"], dropout=1.0)


def test_fresh_online_adapter_leaves_outputs_unchanged(base, x) -> None:
    y_base = base(x)
    peft_model = adapters.attach(base, SPEC)
    assert torch.equal(peft_model(x), y_base)

    _pretend_trained(peft_model)
    adapters.fuse(peft_model, alpha=0.5)
    y_offline = peft_model(x)
    assert not torch.allclose(y_offline, y_base)  # the fused adapter does act
    adapters.add_online(peft_model, SPEC)
    assert peft_model.active_adapters == [adapters.OFFLINE, adapters.ONLINE]
    assert torch.equal(peft_model(x), y_offline)


def test_training_changes_only_online_parameters(base, x) -> None:
    peft_model = _with_offline(base)
    adapters.add_online(peft_model, SPEC)
    trainable = {n for n, p in peft_model.named_parameters() if p.requires_grad}
    assert trainable and all(".online." in n and "lora_" in n for n in trainable)
    assert len(trainable) == 4  # A and B of enc and mid

    before = {n: p.detach().clone() for n, p in peft_model.named_parameters()}
    optimizer = torch.optim.Adam([p for p in peft_model.parameters() if p.requires_grad], lr=1e-2)
    target = torch.randn(8, 3)
    for _ in range(3):
        optimizer.zero_grad()
        loss = nn.functional.mse_loss(peft_model(x), target) + 0.5 * adapters.ortho_loss(peft_model)
        loss.backward()
        optimizer.step()

    for name, param in peft_model.named_parameters():
        if name in trainable:
            assert not torch.equal(param, before[name]), name
        else:
            assert torch.equal(param, before[name]), name


def _set_b(peft_model, adapter: str, values: dict[str, torch.Tensor]) -> None:
    layers = {n: m for n, m in peft_model.base_model.model.named_modules() if isinstance(m, LoraLayer)}
    with torch.no_grad():
        for name, value in values.items():
            layers[name].lora_B[adapter].weight.copy_(value)


def test_ortho_loss_orthogonal_zero_overlap_positive_and_hand_computed(base) -> None:
    peft_model = adapters.attach(base, SPEC)
    zero = adapters.ortho_loss(peft_model)  # round 1: no offline adapter
    assert zero.item() == 0.0 and zero.requires_grad

    _pretend_trained(peft_model)
    adapters.fuse(peft_model, alpha=0.9)
    adapters.add_online(peft_model, SPEC)
    # Orthogonal column spaces: columns 0-1 of an orthogonal basis for offline, 2-3 for online.
    q, _ = torch.linalg.qr(torch.randn(16, 16))
    b_off = {n: q[:, :2] @ torch.randn(2, 2) for n in ("enc", "mid")}
    _set_b(peft_model, adapters.OFFLINE, b_off)
    _set_b(peft_model, adapters.ONLINE, {n: q[:, 2:4] @ torch.randn(2, 2) for n in ("enc", "mid")})
    assert adapters.ortho_loss(peft_model).item() < 1e-12

    b_on = {n: torch.randn(16, 2) for n in ("enc", "mid")}
    _set_b(peft_model, adapters.ONLINE, b_on)
    loss = adapters.ortho_loss(peft_model)
    by_hand = sum(((b_off[n].T @ b_on[n]) ** 2).sum() for n in b_on)
    assert loss.item() > 0
    # float32 sums of squares of 16 x 2 products: relative error ~1e-6 at most on any BLAS
    torch.testing.assert_close(loss.double(), by_hand.double(), rtol=1e-5, atol=0.0)

    layers = {n: m for n, m in peft_model.base_model.model.named_modules() if isinstance(m, LoraLayer)}
    for layer in layers.values():  # even if someone unfroze B_offline, L_ortho must not move it
        layer.lora_B[adapters.OFFLINE].weight.requires_grad_(True)
    adapters.ortho_loss(peft_model).backward()
    for name, layer in layers.items():
        assert layer.lora_B[adapters.OFFLINE].weight.grad is None
        assert layer.lora_A[adapters.ONLINE].weight.grad is None  # L_ortho does not involve A
        p, b = b_off[name].double(), b_on[name].double()
        grad_by_hand = 2 * p @ p.T @ b  # d/dB ||P^T B||^2, in float64
        # The float32 gradient sums 16 x 2 products whose terms can cancel, so its error scales
        # with the terms, not with the result: bound it by 16 terms x eps(float32) x their size,
        # with a 10x margin (a CPU with other BLAS kernels differed by 2e-7 on a 2e-3 entry).
        scale = (2 * p.abs() @ p.abs().T @ b.abs()).max().item()
        torch.testing.assert_close(layer.lora_B[adapters.ONLINE].weight.grad.double(), grad_by_hand,
                                   rtol=0.0, atol=10 * 16 * 1.2e-7 * scale)


@pytest.mark.parametrize("rule", ["ema", "residual"])
def test_fuse_matches_its_formula_over_three_rounds(base, rule) -> None:
    alpha = 0.7
    keep = alpha if rule == "ema" else 1.0  # residual: earlier rounds are never shrunk
    peft_model = adapters.attach(base, SPEC)
    d_off: dict[str, torch.Tensor] = {}
    for round_ in range(1, 4):
        if round_ > 1:
            adapters.add_online(peft_model, SPEC)
        _pretend_trained(peft_model)
        d_on = adapters.dense_deltas(peft_model, adapters.ONLINE)
        expected = {n: keep * d_off.get(n, 0.0) + (1 - alpha) * d_on[n] for n in d_on}

        report = adapters.fuse(peft_model, alpha=alpha, rule=rule)

        d_off = adapters.dense_deltas(peft_model, adapters.OFFLINE)
        assert d_off.keys() == {"enc", "mid"}
        for name in expected:
            assert torch.allclose(d_off[name], expected[name], atol=TOL, rtol=0)
        assert report.max_abs_deviation < TOL and report.rule == rule
        assert report.rank_before["enc"] == (SPEC.r * (round_ - 1), SPEC.r)
        assert report.rank_after == {"enc": SPEC.r * round_, "mid": SPEC.r * round_}
        assert report.overall_truncation_error == 0.0
        assert list(peft_model.peft_config) == [adapters.OFFLINE]
        assert not any(p.requires_grad for p in peft_model.parameters())


@pytest.mark.parametrize("rule", ["ema", "residual"])
def test_a_layer_with_an_alpha_of_its_own_follows_its_formula_and_the_others_the_common_one(base, rule) -> None:
    alpha, own = 0.5, 0.0
    peft_model = adapters.attach(base, SPEC)
    for round_ in range(1, 3):
        if round_ > 1:
            adapters.add_online(peft_model, SPEC)
        _pretend_trained(peft_model)
        d_off = adapters.dense_deltas(peft_model, adapters.OFFLINE)
        d_on = adapters.dense_deltas(peft_model, adapters.ONLINE)
        report = adapters.fuse(peft_model, alpha=alpha, rule=rule, alphas={"enc": own, "mid": alpha})
        fused = adapters.dense_deltas(peft_model, adapters.OFFLINE)
        for name, a in (("enc", own), ("mid", alpha)):
            keep = a if rule == "ema" else 1.0
            assert torch.allclose(fused[name], keep * d_off.get(name, 0.0) + (1 - a) * d_on[name], atol=TOL, rtol=0)
        assert report.layer_alpha == {"enc": own} and report.max_abs_deviation < TOL


def test_alphas_naming_an_unadapted_layer_or_out_of_range_raise_and_leave_the_model_alone(base) -> None:
    peft_model = adapters.attach(base, SPEC)
    assert adapters.layer_names(peft_model) == ["enc", "mid"]
    with pytest.raises(ValueError, match=r"not adapted layers: \['head'\]"):
        adapters.fuse(peft_model, alpha=0.5, alphas={"head": 0.0})
    with pytest.raises(ValueError, match=r"\{'enc': 1.5\}"):
        adapters.fuse(peft_model, alpha=0.5, alphas={"enc": 1.5})
    assert list(peft_model.peft_config) == [adapters.ONLINE]


def test_alpha_outside_unit_interval_raises_and_leaves_model_alone(base) -> None:
    peft_model = adapters.attach(base, SPEC)
    for alpha in (-0.1, 1.5):
        with pytest.raises(ValueError, match=rf"alpha={alpha}"):
            adapters.fuse(peft_model, alpha=alpha)
    assert list(peft_model.peft_config) == [adapters.ONLINE]
    with pytest.raises(ValueError, match="rule='mean'"):
        adapters.fuse(peft_model, alpha=0.5, rule="mean")
    assert list(peft_model.peft_config) == [adapters.ONLINE]


@pytest.mark.parametrize("cap", [1, 3])
def test_rank_cap_truncates_optimally_and_reports_the_error(base, cap) -> None:
    alpha = 0.8
    peft_model = _with_offline(base, rounds=2)  # offline rank 4
    adapters.add_online(peft_model, SPEC)
    _pretend_trained(peft_model)
    d_off = adapters.dense_deltas(peft_model, adapters.OFFLINE)
    d_on = adapters.dense_deltas(peft_model, adapters.ONLINE)
    formula = {n: alpha * d_off[n] + (1 - alpha) * d_on[n] for n in d_on}  # rank 6 (generic)

    report = adapters.fuse(peft_model, alpha=alpha, rank_cap=cap)

    fused = adapters.dense_deltas(peft_model, adapters.OFFLINE)
    assert peft_model.peft_config[adapters.OFFLINE].r <= cap
    err2 = norm2 = 0.0
    for name, target in formula.items():
        assert torch.linalg.matrix_rank(fused[name]) <= cap
        measured = torch.linalg.norm(fused[name] - target) / torch.linalg.norm(target)
        s = torch.linalg.svdvals(target)
        eckart_young = s[cap:].square().sum().sqrt() / s.square().sum().sqrt()  # best rank-cap error
        assert report.truncation_error[name] == pytest.approx(measured.item(), abs=1e-12)
        assert measured.item() == pytest.approx(eckart_young.item(), abs=TOL)
        err2 += torch.linalg.norm(fused[name] - target).item() ** 2
        norm2 += torch.linalg.norm(target).item() ** 2
    assert report.overall_truncation_error == pytest.approx((err2 / norm2) ** 0.5, abs=1e-12)
    assert report.overall_truncation_error > 0.01  # a cap below the true rank 6 does lose something


def test_rank_cap_at_or_above_true_rank_is_lossless(base) -> None:
    peft_model = _with_offline(base)
    adapters.add_online(peft_model, SPEC)
    _pretend_trained(peft_model)
    report = adapters.fuse(peft_model, alpha=0.5, rank_cap=10)  # true rank 2 + 2 = 4
    assert report.overall_truncation_error < TOL
    assert report.max_abs_deviation < TOL
    assert report.rank_after == {"enc": 4, "mid": 4}
    assert peft_model.peft_config[adapters.OFFLINE].r == 4


def test_save_load_round_trips_bit_exactly_with_grown_rank(base, x, tmp_path) -> None:
    fresh_base = copy.deepcopy(base)
    peft_model = _with_offline(base, rounds=2)  # offline rank grew to 4
    adapters.add_online(peft_model, SPEC)
    _pretend_trained(peft_model)
    adapters.save_adapter(peft_model, adapters.OFFLINE, tmp_path / "offline")
    adapters.save_adapter(peft_model, adapters.ONLINE, tmp_path / "online")
    config = json.loads((tmp_path / "offline" / "adapter_config.json").read_text())
    assert (config["r"], config["lora_alpha"]) == (4, 4.0)
    assert (tmp_path / "offline" / "adapter_model.safetensors").is_file()

    loaded = adapters.load_adapter(fresh_base, tmp_path / "offline", adapters.OFFLINE)
    loaded = adapters.load_adapter(loaded, tmp_path / "online", adapters.ONLINE)

    assert loaded.active_adapters == [adapters.OFFLINE, adapters.ONLINE]
    assert torch.equal(loaded(x), peft_model(x))
    original, restored = _lora_weights(peft_model), _lora_weights(loaded)
    assert original.keys() == restored.keys()
    assert all(torch.equal(original[n], restored[n]) for n in original)
    trainable = {n for n, p in loaded.named_parameters() if p.requires_grad}
    assert trainable == {n for n, p in peft_model.named_parameters() if p.requires_grad}


def test_merge_into_base_matches_adapted_model_and_leaves_it_alone(base, x) -> None:
    base_weights = {n: p.detach().clone() for n, p in base.state_dict().items()}
    peft_model = _with_offline(base, rounds=2)
    y_adapted = peft_model(x)
    state_before = {n: t.clone() for n, t in peft_model.state_dict().items()}

    merged = adapters.merge_into_base(peft_model)

    assert type(merged) is ToyPolicy
    assert not any(isinstance(m, LoraLayer) for m in merged.modules())
    assert torch.allclose(merged(x), y_adapted, atol=TOL, rtol=0)
    d_off = adapters.dense_deltas(peft_model, adapters.OFFLINE)
    w_deploy = base_weights["enc.weight"].double() + d_off["enc"]
    assert torch.allclose(merged.enc.weight.double(), w_deploy, atol=TOL)
    assert torch.equal(merged.head.weight, base_weights["head.weight"])
    state_after = peft_model.state_dict()
    assert state_before.keys() == state_after.keys()
    assert all(torch.equal(state_before[n], state_after[n]) for n in state_before)
    assert torch.equal(peft_model(x), y_adapted)


def test_merge_into_base_ignores_online_adapter(base, x) -> None:
    peft_model = _with_offline(base)
    y_deploy = peft_model(x)
    adapters.add_online(peft_model, SPEC)
    _pretend_trained(peft_model)
    assert not torch.allclose(peft_model(x), y_deploy)
    assert torch.allclose(adapters.merge_into_base(peft_model)(x), y_deploy, atol=TOL, rtol=0)


def test_adapter_parameter_count(base) -> None:
    peft_model = _with_offline(base, rounds=2)
    adapters.add_online(peft_model, SPEC)
    assert adapters.adapter_parameter_count(peft_model, adapters.ONLINE) == 2 * (6 + 16) + 2 * (16 + 16)
    assert adapters.adapter_parameter_count(peft_model, adapters.OFFLINE) == 4 * (6 + 16) + 4 * (16 + 16)
