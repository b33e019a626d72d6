"""The typed config tree: profiles and validation messages that name field and value."""
from __future__ import annotations

import pytest
from pydantic import ValidationError

from sentinel.config import LoopConfig, PolicyConfig, SECLConfig, loop_profile, pretrain_profile


def test_paper_profile_keeps_the_papers_values_and_its_own_lineage():
    assert SECLConfig().alpha == 0.9
    c = loop_profile("paper")
    assert (c.secl.tau_low, c.secl.tau_high, c.secl.alpha, c.secl.beta) == (0.2, 0.8, 0.9, 0.5)
    assert (c.collect.strategy, c.collect.rows, c.lora.scope) == ("successes", "every_step", "all")
    assert c.variant == "paper" and c.tracking.model_name != LoopConfig().tracking.model_name
    assert c.tracking.base_model == LoopConfig().tracking.model_name
    d = loop_profile("default")  # the measured learning step (bench.strategies)
    assert (d.secl.alpha, d.lora.scope, d.collect.rows, d.selection.rule) == (0.5, "action", "decisions", "sequential")
    assert (d.collect.hindsight, c.collect.hindsight) == (24, 0)  # relabelled failures: the default, not the paper's


def test_profiles_exist_and_unknown_suggests():
    assert loop_profile("smoke").profile == "smoke"
    assert pretrain_profile("default").profile == "default"
    with pytest.raises(ValueError, match="did you mean 'default'"):
        loop_profile("defualt")


def test_tau_order():
    with pytest.raises(ValidationError, match="tau_low=0.9, tau_high=0.1"):
        SECLConfig(tau_low=0.9, tau_high=0.1)


@pytest.mark.parametrize("field,value", [("tau_low", -0.1), ("tau_high", 1.5), ("alpha", 1.1), ("alpha", -0.5)])
def test_out_of_range(field, value):
    with pytest.raises(ValidationError) as e:
        SECLConfig(**{field: value})
    assert field in str(e.value) and str(value) in str(e.value)


def test_episodes_must_be_positive():
    with pytest.raises(ValidationError, match="eval_episodes"):
        LoopConfig(eval_episodes=0)


def test_unknown_field_rejected():
    with pytest.raises(ValidationError, match="tau_middle"):
        SECLConfig(tau_middle=0.5)


def test_policy_shape_checks():
    with pytest.raises(ValidationError, match="execute=9, chunk=8"):
        PolicyConfig(execute=9)


def test_config_round_trips_through_json():
    c = loop_profile("smoke")
    assert LoopConfig.model_validate_json(c.model_dump_json()) == c


def test_every_round_and_every_retry_collects_on_its_own_block_of_starts():
    from sentinel.config import ATTEMPT_SLOTS, COLLECT_BLOCK, CollectConfig, collect_block

    blocks = {(k, a): collect_block(k, a, fresh_starts=True) for k in range(1, 6) for a in range(3)}
    assert len(set(blocks.values())) == len(blocks)              # no two (round, attempt) share starts
    assert collect_block(1, 0, True) == 0                         # round 1 keeps the seeds it always had
    assert {collect_block(k, 0, fresh_starts=False) for k in range(1, 6)} == {0}  # the old rule: same starts
    assert collect_block(3, 2, fresh_starts=False) == 2
    cfg = CollectConfig()
    top = cfg.seed_offset + (collect_block(1000, ATTEMPT_SLOTS - 1, True) + 1) * COLLECT_BLOCK
    assert top < 2**32                                            # still a valid simulator seed after 1000 rounds
    with pytest.raises(ValueError, match="attempt must be in"):
        collect_block(2, ATTEMPT_SLOTS, True)
    with pytest.raises(ValidationError, match="starts=5000, attempts=4"):
        CollectConfig(starts=5000, attempts=4)
