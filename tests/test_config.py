"""The typed config tree: profiles, overrides that keep the profile, and validation messages that
name field and value."""
from __future__ import annotations

import json
import typing
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError

from flows.ablation import ARM_CHANGES
from sentinel import overrides as ov
from sentinel.config import (
    NO_STATE_LABELS,
    PROFILES,
    CollectConfig,
    LoopConfig,
    PolicyConfig,
    PretrainConfig,
    ProfileName,
    SECLConfig,
    docs,
    loop_config,
    pretrain_config,
)

REPO = Path(__file__).resolve().parents[1]
BUILDERS = {"loop": (loop_config, LoopConfig), "pretrain": (pretrain_config, PretrainConfig)}


def test_paper_profile_keeps_the_papers_values_and_its_own_lineage():
    c = loop_config("paper")
    assert (c.secl.tau_low, c.secl.tau_high, c.secl.alpha, c.secl.beta, c.secl.fusion) == (0.2, 0.8, 0.9, 0.5, "ema")
    assert (c.collect.strategy, c.collect.rows, c.lora.scope) == ("successes", "every_step", "all")
    assert (c.collect.state_labels, c.collect.reasoner_failures, c.train.context_anchor) == (False, 0, 0.0)
    assert c.variant == "paper" and c.tracking.model_name != LoopConfig().tracking.model_name
    assert c.tracking.base_model == LoopConfig().tracking.model_name
    d = loop_config("default")  # the measured learning step (bench.secl's `reasoner` arm, docs/results.md)
    assert (d.secl.alpha, d.secl.fusion, d.lora.scope, d.collect.rows, d.selection.rule) == (
        0.5, "residual", "all", "decisions", "sequential")
    assert (d.collect.state_labels, d.collect.reasoner_failures, d.train.context_anchor) == (True, 24, 10.0)
    assert (d.collect.hindsight, c.collect.hindsight) == (24, 0)  # relabelled failures: the default, not the paper's


def test_the_default_profile_is_the_fields_own_defaults():
    assert loop_config("default") == LoopConfig() and pretrain_config("default") == PretrainConfig()
    assert PROFILES["default"] == {"loop": {}, "pretrain": {}}


def test_profiles_exist_and_unknown_suggests():
    assert set(typing.get_args(ProfileName)) == set(PROFILES)  # the flows' parameter type names every profile
    for name in PROFILES:
        assert loop_config(name).profile == name and pretrain_config(name).profile == name
    with pytest.raises(ValueError, match="did you mean 'default'"):
        loop_config("defualt")


def _other(value, info):
    """Values other than `value` that the field's type may admit (the model's validators decide)."""
    return [v for v in _candidates(value, info) if v != value and not (isinstance(value, tuple) and tuple(v) == value)]


def _candidates(value, info):
    ann = info.annotation
    args = typing.get_args(ann)
    if typing.get_origin(ann) is typing.Literal:
        return [a for a in args if a != value]
    if isinstance(value, bool):
        return [not value]
    if isinstance(value, int):
        return [value + 1, max(value - 1, 1), 1]
    if isinstance(value, float):
        return [value / 2, (value + 1) / 2, value * 2 + 0.1]
    if isinstance(value, str):
        return [value + "-x"]
    if isinstance(value, (list, tuple)):
        return [list(value[:1]), list(value[:-1])] if len(value) > 1 else [list(value) * 2]
    if value is None:
        return [1, 0.5, "x"]
    return []


def _leaves(model: type[BaseModel], prefix: str = ""):
    for name, info in model.model_fields.items():
        sub = ov.model_of(info.annotation)
        if sub is not None:
            yield from _leaves(sub, f"{prefix}{name}.")
        else:
            yield prefix + name, info


def _get(cfg: BaseModel, key: str):
    for part in key.split("."):
        cfg = getattr(cfg, part)
    return cfg


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out |= _flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {prefix + k: v}
    return out


@pytest.mark.parametrize("part", ["loop", "pretrain"])
@pytest.mark.parametrize("profile", sorted(PROFILES))
def test_overriding_one_field_keeps_every_other_field_of_the_profile(profile, part):
    """For every profile and every field that admits another value: exactly that field changes, both
    as a dotted key and as `KEY=VALUE` text; and every config group has such a field."""
    build, model = BUILDERS[part]
    base = build(profile)
    before = _flat(base.model_dump(mode="json"))
    groups_seen: set[str] = set()
    for key, info in _leaves(model):
        if key == "profile":
            continue
        for value in _other(_get(base, key), info):
            try:
                cfg = build(profile, {key: value})
            except ValueError:
                continue  # the model refuses this value (bounds, cross-field rules): try the next one
            after = _flat(cfg.model_dump(mode="json"))
            changed = {k for k in before if before[k] != after[k]}
            assert changed == {key}, (profile, key, value, changed)
            text = value if isinstance(value, str) else json.dumps(value)
            assert build(profile, [f"{key}={text}"]) == cfg, (key, text)
            groups_seen.add(key.rsplit(".", 1)[0] if "." in key else "")
            break
    groups = {name for name, _ in _leaves(model) if "." in name}
    assert {g.rsplit(".", 1)[0] for g in groups} <= groups_seen


def test_group_overrides_merge_and_never_fall_back_to_class_defaults():
    """The silent changes this interface exists to prevent: a partial group keeps the profile's other
    fields of that group (pydantic alone would fill them from the class)."""
    assert loop_config("default", {"secl": {"alpha": 0.3}}).secl.fusion == "residual"
    c = loop_config("paper", {"collect": {"budget": 32}})
    assert (c.collect.budget, c.collect.starts, c.collect.rows, c.collect.hindsight) == (32, 96, "every_step", 0)
    s = loop_config("smoke", {"secl.alpha": 0.3, "gate.enabled": False})
    assert (s.grid, s.secl.fusion, s.secl.tau_high, s.gate.enabled) == ("smoke", "ema", 1.0, False)


def test_unknown_keys_and_bad_values_name_the_field_the_value_and_the_nearest_name():
    with pytest.raises(ValueError, match="unknown key 'secl.alhpa'; did you mean 'secl.alpha'"):
        loop_config("default", {"secl.alhpa": 0.3})
    with pytest.raises(ValueError, match="unknown key 'colect.budget'; did you mean 'collect.budget'"):
        loop_config("smoke", ["colect.budget=3"])
    with pytest.raises(ValueError, match=r"secl.alpha=3: Input should be less than or equal to 1"):
        loop_config("default", {"secl.alpha": 3})
    with pytest.raises(ValueError, match="'secl.alpha' is a value, not a group"):
        loop_config("default", {"secl.alpha.x": 1})
    with pytest.raises(ValueError, match="collect.hindsight to 0 for 'expert'"):
        loop_config("default", {"collect.strategy": "expert"})
    with pytest.raises(ValueError, match="'profile' is not a field to override"):
        loop_config("default", {"profile": "smoke"})
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        loop_config("default", ["secl.alpha"])


def test_assignments_parse_as_yaml():
    assert ov.parse_assignments(["a=0.3", "b=false", "c=null", "d=[1, 2]", "e=tcp://h:8786", "f=3"]) == {
        "a": 0.3, "b": False, "c": None, "d": [1, 2], "e": "tcp://h:8786", "f": 3}
    assert loop_config("default", ["runner.address=tcp://10.0.0.2:8786"]).runner.address == "tcp://10.0.0.2:8786"


def test_section_gives_one_config_sections_fields_that_the_section_accepts():
    fields = ov.section(NO_STATE_LABELS, "collect")
    assert fields and all("." not in k for k in fields)
    assert CollectConfig(**fields).model_dump(include=set(fields)) == fields
    assert ov.section({"secl.alpha": 0.3, "collect.starts": 4}, "secl") == {"alpha": 0.3}


def test_config_docs_are_current():
    """docs/config.md is generated: regenerate with `python -m sentinel.config docs > docs/config.md`."""
    assert (REPO / "docs" / "config.md").read_text() == docs()


def test_tau_order():
    with pytest.raises(ValidationError, match="tau_low=0.9, tau_high=0.1"):
        SECLConfig(tau_low=0.9, tau_high=0.1)


@pytest.mark.parametrize("field,value", [("tau_low", -0.1), ("tau_high", 1.5), ("alpha", 1.1), ("alpha", -0.5),
                                         ("reasoner_alpha", 1.5)])
def test_out_of_range(field, value):
    with pytest.raises(ValidationError) as e:
        SECLConfig(**{field: value})
    assert field in str(e.value) and str(value) in str(e.value)


def test_reasoner_alpha_needs_the_reasoner_to_train():
    with pytest.raises(ValueError, match="secl.reasoner_alpha .* lora.scope='action' .* reasoner_alpha=0.0"):
        loop_config("default", {"secl.reasoner_alpha": 0.0, **ARM_CHANGES["action_only"]})
    assert loop_config("default", {"secl.reasoner_alpha": 0.0}).secl.reasoner_alpha == 0.0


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
    c = loop_config("smoke")
    assert LoopConfig.model_validate_json(c.model_dump_json()) == c


def test_a_collection_block_must_hold_every_start_and_attempt():
    with pytest.raises(ValidationError, match="starts=5000, attempts=4"):
        CollectConfig(starts=5000, attempts=4)
