"""The frontier's edit space (envs/frontier.py): invariants of edits, proposals and the grid file."""
from __future__ import annotations

import numpy as np
import pytest

from envs import frontier as fr
from envs.settings import SettingsGrid, load_grid

GRID = load_grid("default")


def _fields(s) -> dict:
    return s.model_dump(exclude={"name"})


@pytest.mark.parametrize("direction", ["harder", "easier"])
def test_every_edit_moves_one_knob_one_rung_and_nothing_else(direction):
    seen = set()
    for s in GRID.settings:
        for child, e in fr.edits(s, direction):
            knob = fr.BY_NAME[e.knob]
            assert e.parent == s.name and e.direction == direction
            assert fr.knob_value(s, knob) == e.before and fr.knob_value(child, knob) == e.after
            assert e.after in knob.ladder and knob.step(e.before, direction) == e.after
            moved = knob.sign * (float(e.after) - float(e.before))
            assert moved > 0 if direction == "harder" else moved < 0
            for other in fr.KNOBS:  # every other knob as it was
                if other is not knob and s.family in other.families:
                    assert fr.knob_value(child, other) == fr.knob_value(s, other), (child.name, other.name)
            same = {k: v for k, v in _fields(child).items() if k not in ("env_kwargs", "wrappers")}
            assert same == {k: v for k, v in _fields(s).items() if k not in ("env_kwargs", "wrappers")}
            assert child.name == fr.child_name(s.name, knob, e.after) and child.name not in seen
            assert fr.edit(s, knob, direction)[0] == child  # stable: the same edit, the same setting
            seen.add(child.name)
    assert seen


def test_a_knob_outside_its_family_or_at_the_end_of_its_ladder_gives_no_edit():
    stack, pick = GRID["stack_nominal"], GRID["pick_tight_goal"]
    assert fr.edit(stack, "distractor", "harder") is None and fr.edit(stack, "thresh", "harder") is None
    assert fr.edit(pick, "thresh", "harder") is None  # 1 cm: the ladder's last rung
    easier, e = fr.edit(pick, "thresh", "easier")
    assert (e.before, e.after) == (0.01, 0.015)
    back, e2 = fr.edit(easier, "thresh", "harder")
    assert e2.after == 0.01 and _fields(back) == _fields(pick)


def test_a_wrapper_knob_adds_the_wrapper_or_changes_its_parameter():
    child, e = fr.edit(GRID["pick_nominal"], "disturb", "harder")
    assert (e.before, e.after) == (0.0, 0.05) and [w.name for w in child.wrappers] == ["action_disturbance"]
    assert child.wrappers[0].kwargs == {"prob": 0.05, "magnitude": 0.1}
    harder, e = fr.edit(GRID["pick_disturbed"], "disturb", "harder")
    assert (e.before, e.after) == (0.05, 0.1) and harder.wrappers[0].kwargs["prob"] == 0.1


def test_proposals_edit_mastered_settings_harder_and_those_below_the_band_easier():
    sr = {"pick_nominal": 0.95, "push_nominal": 0.9, "pick_small_cube": 0.05, "stack_nominal": 0.4}
    out = fr.propose(GRID.settings, sr, 0.2, 0.8, 100, np.random.default_rng(0))
    by_parent = {}
    for _, e in out:
        by_parent.setdefault(e.parent, set()).add(e.direction)
    assert by_parent == {"pick_nominal": {"harder"}, "push_nominal": {"harder"}, "pick_small_cube": {"easier"}}
    assert len(out) == sum(len(fr.edits(GRID[p], d.pop())) for p, d in by_parent.items())
    names = [c.name for c, _ in out]
    assert len(set(names)) == len(names) and not set(names) & {s.name for s in GRID.settings}


def test_proposals_take_parents_in_turn_skip_known_names_and_are_seeded():
    sr = {s.name: 0.95 for s in GRID.settings}
    first = fr.propose(GRID.settings, sr, 0.2, 0.8, 5, np.random.default_rng(1))
    assert len(first) == 5 and len({e.parent for _, e in first}) == 5  # five parents, one edit each
    again = fr.propose(GRID.settings, sr, 0.2, 0.8, 5, np.random.default_rng(1))
    assert [c.name for c, _ in again] == [c.name for c, _ in first]
    known = {c.name for c, _ in first}
    later = fr.propose(GRID.settings, sr, 0.2, 0.8, 200, np.random.default_rng(1), known=known)
    assert not known & {c.name for c, _ in later}
    assert fr.propose(GRID.settings, sr, 0.2, 0.8, 0, np.random.default_rng(1)) == []
    with pytest.raises(ValueError, match="limit"):
        fr.propose(GRID.settings, sr, 0.2, 0.8, -1, np.random.default_rng(1))


def test_a_grown_grid_is_written_as_a_grid_file_that_loads_back(tmp_path):
    children = [c for c, _ in fr.propose(GRID.settings, {"pick_disturbed": 0.9, "pull_nominal": 0.95}, 0.2, 0.8, 4,
                                         np.random.default_rng(0))]
    grown = SettingsGrid(name="default", settings=[*GRID.settings, *children])
    path = tmp_path / "grid.yaml"
    path.write_text(fr.grid_yaml(grown))
    assert load_grid(str(path)) == grown


def test_a_ladder_must_be_monotone_with_distinct_rungs():
    with pytest.raises(ValueError, match="monotone"):
        fr.Knob("bad", "env", "spawn_half_size", (0.1, 0.2, 0.15), 0.1)
    with pytest.raises(ValueError, match="distinct"):
        fr.Knob("bad", "env", "spawn_half_size", (0.1,), 0.1)


def test_a_family_tree_replays_to_the_same_settings_and_a_broken_one_is_named():
    rng = np.random.default_rng(3)
    first = fr.propose(GRID.settings, {"pick_nominal": 0.95}, 0.2, 0.8, 2, rng)
    grown = [*GRID.settings, *(c for c, _ in first)]
    second = fr.propose(grown, {c.name: 0.9 for c, _ in first}, 0.2, 0.8, 2, rng)  # grandchildren
    tree = [fr.Admission.of(e, c.name, r, 0.5, 12).as_dict() for r, batch in ((1, first), (2, second))
            for c, e in batch]
    assert fr.replay(GRID.settings, tree) == [*grown, *(c for c, _ in second)]
    assert fr.replay(GRID.settings, tree[:2]) == grown
    with pytest.raises(ValueError, match="parent"):
        fr.replay(GRID.settings, tree[2:])
    bad = [{**tree[0], "after": 123.0}]
    with pytest.raises(ValueError, match="edit space changed"):
        fr.replay(GRID.settings, bad)


def test_held_out_settings_are_edit_chains_outside_the_grid_and_seeded():
    a = fr.held_out(GRID.settings, 6, np.random.default_rng(5))
    b = fr.held_out(GRID.settings, 6, np.random.default_rng(5))
    assert a == b and len({s.name for s in a}) == 6 and not {s.name for s in a} & {s.name for s in GRID.settings}
    tasks = [_fields(s) for s in a]
    assert all(t not in [_fields(g) for g in GRID.settings] for t in tasks)
    assert all(tasks.count(t) == 1 for t in tasks)
    for s in a:
        parent, *chain = s.name.split("__")
        assert parent in {g.name for g in GRID.settings} and 1 <= len(chain) <= 3
        assert s.family == GRID[parent].family
    assert fr.held_out(GRID.settings, 6, np.random.default_rng(6)) != a
    with pytest.raises(ValueError, match="n must be"):
        fr.held_out(GRID.settings, -1, np.random.default_rng(0))


def test_an_edit_back_to_the_nominal_value_unsets_the_knob():
    child, e = fr.edit(GRID["pick_disturbed"], "disturb", "easier")
    assert (e.before, e.after) == (0.05, 0.0) and child.wrappers == []  # a disturbance of probability 0: none
    wide, _ = fr.edit(GRID["pick_nominal"], "spawn", "harder")
    back, _ = fr.edit(wide, "spawn", "easier")
    assert back.env_kwargs == {} and _fields(back) == _fields(GRID["pick_nominal"])
