"""Settings and grids: validation messages and shipped grids (no simulation)."""
from __future__ import annotations

import pytest
from pydantic import ValidationError

from envs.families import FAMILIES, INSTRUCTIONS
from envs.settings import Setting, SettingsError, SettingsGrid, WrapperSpec, available_grids, load_grid


def _setting(**overrides) -> dict:
    return {"name": "x", "family": "pick_cube", **overrides}


def test_yaml_that_does_not_parse_names_file_and_line(tmp_path):
    path = tmp_path / "broken.yaml"
    path.write_text("name: broken\nsettings:\n  - name: a\n    family: [pick_cube\n")
    with pytest.raises(SettingsError) as e:
        load_grid(str(path))
    assert "broken.yaml" in str(e.value)
    assert "line" in str(e.value)


def test_invalid_setting_in_file_names_file(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("settings:\n  - {name: a, family: pick_cube, episodes: 0}\n")
    with pytest.raises(SettingsError, match="bad.yaml.*episodes must be > 0"):
        load_grid(str(path))


def test_unknown_env_id_names_field_value_and_close_match():
    with pytest.raises(ValidationError) as e:
        Setting(**_setting(env_id="SECL-PickCub-v1"))
    msg = str(e.value)
    assert "env_id 'SECL-PickCub-v1'" in msg
    assert "did you mean" in msg and "SECL-PickCube-v1" in msg


def test_env_id_of_another_family_is_rejected():
    with pytest.raises(ValidationError, match="env_id 'PushCube-v1' is not a pick_cube task"):
        Setting(**_setting(env_id="PushCube-v1"))


def test_builtin_env_id_of_the_family_is_accepted():
    assert Setting(**_setting(env_id="PickCube-v1")).env_id == "PickCube-v1"


def test_env_id_defaults_to_the_family_variant():
    for family in FAMILIES:
        assert Setting(name="x", family=family).env_id.startswith("SECL-")


def test_unknown_env_kwarg_suggests_the_knob():
    with pytest.raises(ValidationError, match="env_kwargs key 'cube_half_sise'.*cube_half_size"):
        Setting(**_setting(env_kwargs={"cube_half_sise": 0.01}))


def test_env_kwargs_may_not_override_the_factory():
    with pytest.raises(ValidationError, match="env_kwargs key 'control_mode' is set by make_env"):
        Setting(**_setting(env_kwargs={"control_mode": "pd_joint_pos"}))


def test_stack_takes_no_distractor():
    with pytest.raises(ValidationError, match="'distractor' is not accepted by SECL-StackCube-v1"):
        Setting(name="x", family="stack_cube", env_kwargs={"distractor": True})


@pytest.mark.parametrize("field", ["episodes", "max_episode_steps"])
@pytest.mark.parametrize("value", [0, -3])
def test_non_positive_counts_are_rejected(field, value):
    with pytest.raises(ValidationError) as e:
        Setting(**_setting(**{field: value}))
    assert f"{field} must be > 0, got {value} for setting 'x'" in str(e.value)


def test_negative_seed_is_rejected():
    with pytest.raises(ValidationError, match="seed must be in \\[0, 1048576\\), got -1"):
        Setting(**_setting(seed=-1))


def test_name_must_be_identifier_like():
    with pytest.raises(ValidationError, match="name must match"):
        Setting(**_setting(name="Pick Cube"))


def test_settings_are_frozen_and_forbid_extra_fields():
    s = Setting(**_setting())
    with pytest.raises(ValidationError):
        s.episodes = 3
    with pytest.raises(ValidationError, match="extra"):
        Setting(**_setting(episode=3))


def test_wrapper_kwargs_are_validated():
    WrapperSpec(name="action_disturbance", kwargs={"prob": 0.05, "magnitude": 0.1})
    with pytest.raises(ValidationError, match="bad kwargs.*prob"):
        WrapperSpec(name="action_disturbance", kwargs={"prob": 1.5})
    with pytest.raises(ValidationError, match="bad kwargs.*sigma"):
        WrapperSpec(name="observation_noise", kwargs={"sigma": 0.1})
    with pytest.raises(ValidationError):
        WrapperSpec(name="gaussian_blur", kwargs={})


def test_duplicate_setting_name_is_rejected():
    with pytest.raises(ValidationError, match="duplicate setting name 'a'"):
        SettingsGrid(name="g", settings=[_setting(name="a"), _setting(name="b"), _setting(name="a")])


def test_episode_seeds_and_instruction():
    s = Setting(**_setting(seed=10))
    assert [s.episode_seed(i) for i in range(3)] == [10, 11, 12]
    assert s.instruction == INSTRUCTIONS["pick_cube"]


def test_default_grid_covers_all_families_with_a_nominal_setting_each():
    grid = load_grid("default")
    assert len(grid.settings) >= 12
    assert set(grid.families) == set(FAMILIES)
    nominal = {s.family for s in grid.settings if not s.env_kwargs and not s.wrappers}
    assert nominal == set(FAMILIES)


def test_smoke_grid_is_small_and_cheap():
    grid = load_grid("smoke")
    assert 2 <= len(grid.settings) <= 3
    assert all(s.episodes <= 10 and s.max_episode_steps <= 50 for s in grid.settings)


@pytest.mark.parametrize("name", available_grids())
def test_every_shipped_grid_loads(name):
    assert load_grid(name).name == name


def test_unknown_grid_name_suggests_nearest():
    with pytest.raises(SettingsError, match="unknown grid 'defualt'; did you mean 'default'"):
        load_grid("defualt")


def test_grid_defaults_are_merged_and_a_setting_value_wins(tmp_path):
    path = tmp_path / "g.yaml"
    path.write_text(
        "defaults: {episodes: 4, seed: 7, max_episode_steps: 30}\n"
        "settings:\n"
        "  - {name: a, family: pick_cube}\n"
        "  - {name: b, family: push_cube, episodes: 9}\n"
    )
    a, b = load_grid(str(path)).settings
    assert (a.episodes, a.seed, a.max_episode_steps) == (4, 7, 30)
    assert (b.episodes, b.seed) == (9, 7)


def test_unknown_grid_default_is_rejected(tmp_path):
    path = tmp_path / "g.yaml"
    path.write_text("defaults: {family: pick_cube}\nsettings:\n  - {name: a, family: pick_cube}\n")
    with pytest.raises(SettingsError, match="family"):
        load_grid(str(path))


def test_missing_grid_file(tmp_path):
    with pytest.raises(SettingsError, match="does not exist"):
        load_grid(str(tmp_path / "nope.yaml"))
