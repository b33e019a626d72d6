"""`bench.train`: variants as arms with overrides, and argument errors before any training."""
from __future__ import annotations

import pytest

from bench import train


def test_a_variant_is_an_arm_with_its_overrides_on_the_default_profile():
    cfg = train.variant_config("default:train.encoder_rows=64,train.steps=300")
    assert cfg.lora.scope == "all" and cfg.train.context_anchor == 10.0
    assert cfg.train.encoder_rows == 64 and cfg.train.steps == 300
    old = train.variant_config("action_only")
    assert old.lora.scope == "action" and not old.collect.state_labels and old.train.context_anchor == 0


def test_bad_variants_and_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="unknown arm 'fast'"):
        train.variant_config("fast")
    with pytest.raises(ValueError, match="train.encoder_rows .* context_anchor > 0"):
        train.variant_config("action_only:train.encoder_rows=64")
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        train.variant_config("default:train.steps")
    with pytest.raises(SystemExit):
        train.main(["--dataset", str(tmp_path / "none.npz")])
    (tmp_path / "d.npz").write_bytes(b"")
    with pytest.raises(SystemExit):
        train.main(["--dataset", str(tmp_path / "d.npz"), "--steps", "2"])
    with pytest.raises(SystemExit):
        train.main(["--dataset", str(tmp_path / "d.npz"), "--variant", "nothing"])
