"""The compiled engine (sentinel/engine.py) computes what eager computes, at fixed shapes."""
from __future__ import annotations

import pytest
import torch

from envs.thoughts import ERROR, INITIAL
from sentinel import engine
from sentinel.controller import SentinelController, inference_policy
from sentinel.policy import STATE_DIM, SentinelPolicy
from sentinel.tokenizer import EOS, PAD
from tests.test_policy import CFG, TOK, _force_status


@pytest.fixture(scope="module")
def policy() -> SentinelPolicy:
    torch.manual_seed(0)
    p = SentinelPolicy(CFG, TOK).eval()
    with torch.no_grad():
        p.lm_head.weight[EOS] *= 5.0  # <eos> depends strongly on the hidden state: rows end at different steps
        p.lm_head.bias[EOS] = -1.0
    return inference_policy(p, "float64")


def _context(policy, b: int):
    mem = torch.stack([TOK.fixed("now : grasp cube", CFG.memory_len) if i % 2 else torch.full((CFG.memory_len,), PAD)
                       for i in range(b)])
    prefix = policy.prefix_tokens(TOK.batch(["push the cube"] * b), mem)
    return policy.encode(torch.randn(b, STATE_DIM, dtype=torch.float64), prefix)[1]


def test_bucket_is_k_or_the_next_power_of_two():
    assert [engine.bucket(n, 4) for n in (1, 3, 4, 5, 8, 9)] == [4, 4, 4, 8, 8, 16]


def test_compiled_integration_matches_eager_for_any_row_count(policy):
    """Rows padded to the bucket change no row's chunk (to float64 rounding)."""
    kernels = engine.CompiledKernels(policy, rows=4)
    torch.manual_seed(1)
    for n in (1, 4, 6):
        ctx = torch.randn(n, CFG.d_model, dtype=torch.float64)
        x = torch.randn(n, CFG.chunk, 4, dtype=torch.float64)
        with torch.inference_mode():
            eager, compiled = policy.integrate(ctx, x), kernels.integrate(ctx, x)
        assert compiled.shape == eager.shape
        torch.testing.assert_close(compiled, eager, rtol=0, atol=1e-12)
    assert kernels.compile_s > 0


def test_compiled_decoding_gives_the_eager_thoughts(policy):
    """Greedy thoughts, with and without drafts, for rows that end at different lengths."""
    kernels = engine.CompiledKernels(policy, rows=4)
    torch.manual_seed(2)
    context = _context(policy, 3)
    status = torch.tensor([INITIAL, ERROR, INITIAL])
    with torch.inference_mode():
        plain = policy.generate_thought(context, status)
        assert len({len(t) for t in plain}) > 1 and all(plain)  # rows end at different steps
        assert policy.generate_thought(context, status, decoder=kernels.decode) == plain
        drafts = [plain[0][:2], None, plain[2]]
        assert policy.generate_thought(context, status, drafts, decoder=kernels.decode) == plain


def test_a_decoder_refuses_another_policy(policy):
    other = inference_policy(SentinelPolicy(CFG, TOK).eval(), "float64")
    kernels = engine.CompiledKernels(policy, rows=4)
    with pytest.raises(ValueError, match="another policy"):
        kernels.decode(other, torch.zeros(1, CFG.d_model), [], torch.zeros(1, 1, dtype=torch.bool), 1,
                       torch.zeros(1, 0, dtype=torch.long))


def test_the_compiled_controller_acts_and_thinks_as_the_eager_one():
    torch.manual_seed(3)
    base = SentinelPolicy(CFG, TOK).eval()
    _force_status(base, ERROR)  # every call thinks
    ctls = {e: SentinelController(base, CFG, "push the cube", engine=e) for e in engine.ENGINES}
    for ctl in ctls.values():
        ctl.reset([5, 6, 7])
    torch.manual_seed(4)
    states = [torch.randn(3, STATE_DIM) for _ in range(6)]
    acts = {e: torch.stack([ctl.act(s) for s in states]) for e, ctl in ctls.items()}
    torch.testing.assert_close(acts["compiled"], acts["eager"], rtol=0, atol=1e-6)
    assert [r.line() for r in ctls["compiled"].log] == [r.line() for r in ctls["eager"].log]
    assert ctls["compiled"].kernels is not None and ctls["eager"].kernels is None


def test_an_unknown_engine_is_refused_by_name():
    with pytest.raises(ValueError, match="engine must be one of eager, compiled, got 'jit'"):
        SentinelController(SentinelPolicy(CFG, TOK), CFG, "push the cube", engine="jit")


def test_solver_variants_name_an_engine_or_are_refused_by_value():
    from bench.solvers import label, parse_variants

    vs = parse_variants("euler:10,euler:10,midpoint:2@compiled")
    assert vs == [("euler", 10, "eager"), ("euler", 10, "eager"), ("midpoint", 2, "compiled")]
    assert [label(v) for v in vs] == ["euler:10", "euler:10", "midpoint:2@compiled"]
    with pytest.raises(ValueError, match="'euler:10@jit'"):
        parse_variants("euler:10@jit")
