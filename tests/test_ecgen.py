"""EC-Gen: the error operators against their formulas, the appendix A.2 label rule on hand-made
segments, bad input failing before generation, and a short real generation on ManiSkill."""
from __future__ import annotations

import json
import re

import h5py
import numpy as np
import pytest

import envs  # noqa: F401  (Vulkan/asset env before ManiSkill)
from envs import ecgen
from envs.ecgen import (
    ERROR_STEPS,
    ERROR_TYPES,
    INITIAL_STEPS,
    NEW_SUBTASK_STEPS,
    TASK_PLANS,
    ECGenConfig,
    action_mask,
    check_spec,
    inject,
    recovery_plan,
    recovery_text,
    sample_pose_delta,
    semantic_shift,
    status_labels,
    step_thoughts,
    task_plan,
    valid_error_types,
)
from envs.ecgen_data import generate, load_ecgen, shard_paths
from envs.experts import Waypoint
from envs.reflections import TEMPLATES, direction_phrase, reflection
from envs.settings import Setting, load_grid
from envs.thoughts import ERROR, INITIAL, NEW_SUBTASK, NORMAL, Memory, apply_thought

CODE = {"I": INITIAL, "N": NORMAL, "S": NEW_SUBTASK, "E": ERROR}
PICK_PLAN = [
    Waypoint((0.1, 0.0, 0.07), "open", "reach above cube", tolerance=0.02),
    Waypoint((0.1, 0.0, 0.02), "open", "descend", tolerance=0.008),
    Waypoint((0.1, 0.0, 0.02), "closed", "grasp", tolerance=0.02, hold_steps=4),
    Waypoint((0.0, 0.1, 0.2), "closed", "carry to goal", tolerance=0.005),
]
GRID = load_grid("ecgen")


def labels(code: str) -> np.ndarray:
    return np.array([CODE[c] for c in code.replace(" ", "")], dtype=np.int8)


def segs(*runs: tuple[int, int]) -> list[int]:
    """(waypoint index, steps) runs -> per-step segment indices."""
    return [i for i, n in runs for _ in range(n)]


# --- the label rule (appendix A.2) ------------------------------------------------------------

def test_label_constants_are_the_papers():
    assert (INITIAL_STEPS, NEW_SUBTASK_STEPS, ERROR_STEPS) == (5, 5, 10)


def test_labels_of_a_clean_episode():
    seg = segs((0, 8), (1, 3), (2, 7), (3, 12))
    kinds = ["normal"] * 4
    #                 seg 0 (8)   seg 1 (3)  seg 2 (7)   seg 3 (12)
    expected = labels("IIIIINNN   SSS        SSSSSNN     SSSSSNNNNNNN")
    np.testing.assert_array_equal(status_labels(seg, kinds), expected)
    assert action_mask(seg, kinds).tolist() == [1.0] * len(seg)


def test_labels_with_an_error_and_a_transition_and_a_zero_step_segment():
    # executed: w0, w1, w'2 (error), w_trans, w2, w3; w2 retried is passed within one step (0 steps)
    kinds = ["normal", "normal", "error", "transition", "normal", "normal"]
    seg = segs((0, 6), (1, 4), (2, 14), (3, 3), (5, 7))
    expected = labels(
        "IIIIIN"          # seg 0: Initial for the first 5 steps of the trajectory
        "SSSS"            # seg 1 (4 steps < 5): all New-subtask
        "NNNN EEEEEEEEEE"  # error seg (14): Normal, then its last 10 steps Error, no New-subtask
        "SSS"             # transition (3): New-subtask
        "SSSSSNN"         # seg 5 (seg 4 had no steps and labels nothing)
    )
    np.testing.assert_array_equal(status_labels(seg, kinds), expected)
    mask = action_mask(seg, kinds)
    assert mask.dtype == np.float32
    np.testing.assert_array_equal(mask, [0.0 if s == 2 else 1.0 for s in seg])


def test_a_short_error_segment_is_all_error_and_initial_wins_over_error():
    kinds = ["error", "normal", "normal"]  # a semantic error at j = 0, recovery goes straight to w0
    seg = segs((0, 7), (1, 3), (2, 6))
    np.testing.assert_array_equal(status_labels(seg, kinds), labels("IIIIIEE SSS SSSSSN"))
    kinds = ["normal", "error", "transition", "normal"]
    seg = segs((0, 6), (1, 3), (2, 2), (3, 6))
    np.testing.assert_array_equal(status_labels(seg, kinds), labels("IIIIIN EEE SS SSSSSN"))


def test_labels_reject_segments_going_backwards():
    with pytest.raises(ValueError, match="non-decreasing"):
        status_labels([0, 1, 0], ["normal"] * 2)


# --- the error operators ------------------------------------------------------------------------

def test_gripper_error_takes_the_previous_gripper_state_then_transition_then_w_j():
    inj = inject(PICK_PLAN, 2, "gripper", hold=6, lift=0.02, transition_subtask="back off from the red cube")
    w = list(inj.waypoints)
    assert inj.kinds == ("normal", "normal", "error", "transition", "normal", "normal")
    assert w[:2] == PICK_PLAN[:2] and w[4:] == PICK_PLAN[2:]
    assert w[2].position == PICK_PLAN[2].position and w[2].gripper == PICK_PLAN[1].gripper == "open"
    assert w[2].subtask == "grasp" and w[2].hold_steps == 6
    assert w[3].position == pytest.approx((0.1, 0.0, 0.04)) and w[3].gripper == "open"
    assert w[3].subtask == "back off from the red cube" and inj.transition == w[3]
    assert inj.offset == (0.0, 0.0, 0.0)


def test_pose_error_adds_delta_exactly_and_keeps_the_gripper():
    delta = (0.031, -0.02, 0.004)
    inj = inject(PICK_PLAN, 3, "pose", delta)
    w = list(inj.waypoints)
    assert w[3].position == tuple(p + d for p, d in zip(PICK_PLAN[3].position, delta))
    assert w[3].gripper == PICK_PLAN[3].gripper and w[3].subtask == PICK_PLAN[3].subtask
    assert inj.kinds == ("normal",) * 3 + ("error", "transition", "normal")
    assert w[5] == PICK_PLAN[3] and w[:3] == PICK_PLAN[:3]
    assert recovery_plan(inj, TASK_PLANS["pick_cube"]) == ("back off", "carry to goal")


def test_semantic_error_adds_the_distractor_shift_and_recovers_directly():
    setting = GRID["pick_distractor"]
    shift = semantic_shift(setting, (0.1, 0.0, 0.02), (-0.05, 0.12, 0.02))
    assert shift == pytest.approx((-0.15, 0.12, 0.0))
    inj = inject(PICK_PLAN, 0, "semantic", shift)
    w = list(inj.waypoints)
    assert w[0].position == tuple(p + s for p, s in zip(PICK_PLAN[0].position, shift))
    assert w[0].gripper == PICK_PLAN[0].gripper
    assert w[1:] == PICK_PLAN and inj.kinds == ("error",) + ("normal",) * 4 and inj.transition is None
    assert recovery_plan(inj, TASK_PLANS["pick_cube"]) == TASK_PLANS["pick_cube"]


def test_pose_delta_is_within_the_magnitude_and_never_downward():
    rng = np.random.default_rng(0)
    for _ in range(200):
        d = np.array(sample_pose_delta(rng, (0.03, 0.06)))
        assert 0.03 - 1e-12 <= np.linalg.norm(d) <= 0.06 + 1e-12 and d[2] >= 0.0


# --- thoughts and memory ------------------------------------------------------------------------

def test_step_thoughts_drive_the_memory_through_the_recovery():
    plan = TASK_PLANS["pick_cube"]
    inj = inject(PICK_PLAN, 2, "gripper", transition_subtask="back off from the red cube")
    seg = segs((0, 6), (1, 4), (2, 12), (3, 3), (4, 5), (5, 8))
    status = status_labels(seg, inj.kinds)
    text = recovery_text(inj, plan, "the gripper stayed open.")
    thoughts = step_thoughts(status, seg, inj.waypoints, plan, text)
    assert [t is None for t in thoughts] == [s == NORMAL for s in status]
    m = Memory()
    for t, (s, th) in enumerate(zip(status, thoughts)):
        m = apply_thought(m, int(s), th)
        if s == ERROR:
            assert m.plan == ("back off from the red cube", "grasp", "carry to goal")
            assert m.now == "back off from the red cube" and m.reflect == "the gripper stayed open."
        if s == NEW_SUBTASK:
            assert m.now == inj.waypoints[seg[t]].subtask
    assert m.now == "carry to goal" and m.reflect == "the gripper stayed open."


def test_reflections_are_plain_lowercase_and_deterministic():
    cases = [("gripper", dict(gripper_case="close")), ("gripper", dict(gripper_case="release")),
             ("pose", dict(delta=(0.04, 0.01, 0.0), reference="red cube")), ("semantic", dict(wrong="yellow cube"))]
    assert all(len(v) >= 3 for v in TEMPLATES.values())
    for error, kw in cases:
        seen = set()
        for seed in range(40):
            a = reflection(np.random.default_rng(seed), error, "grasp", "red cube", **kw)
            assert a == reflection(np.random.default_rng(seed), error, "grasp", "red cube", **kw)
            assert re.fullmatch(r"[a-z ,.]+", a), a
            assert not re.search(r"\b(plan|now|reflect)\s*:", a)
            seen.add(a)
        assert len(seen) >= 3
    assert direction_phrase((0.05, 0.0)) == "beyond" and direction_phrase((-0.05, 0.01)) == "short of"
    assert direction_phrase((0.0, 0.05)) == "to the left of" and direction_phrase((0.01, -0.04)) == "to the right of"
    assert direction_phrase((0.03, 0.03)) == "beyond and to the left of"


# --- bad input ------------------------------------------------------------------------------------

def test_unknown_error_type_is_named():
    with pytest.raises(ValueError, match="unknown error type 'wobble'; valid: gripper, pose, semantic"):
        inject(PICK_PLAN, 1, "wobble", (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="error_types: unknown error type 'wobble'"):
        ECGenConfig(error_types=("pose", "wobble"))
    with pytest.raises(ValueError, match="unknown error type 'wobble'"):
        check_spec(ECGenConfig.model_construct(error_types=("wobble",), error_fraction=0.5), [GRID["pick_nominal"]])


def test_task_without_a_plan_is_named():
    with pytest.raises(ValueError, match="task plan: no plan for family 'fold_towel'"):
        task_plan("fold_towel")


def test_waypoint_index_out_of_range_and_gripper_site_without_a_change():
    with pytest.raises(ValueError, match=r"waypoint index j=4 out of range for the plan of pick_cube of 4 waypoints"):
        inject(PICK_PLAN, 4, "pose", (0.03, 0.0, 0.0), family="pick_cube")
    with pytest.raises(ValueError, match=r"waypoint index j=-1 out of range"):
        inject(PICK_PLAN, -1, "gripper")
    with pytest.raises(ValueError, match=r"gripper error at j=1 of pick_cube.*valid j: \[2\]"):
        inject(PICK_PLAN, 1, "gripper", family="pick_cube")


def test_semantic_error_without_a_distractor_names_the_setting():
    with pytest.raises(ValueError, match="setting 'pick_nominal' has none"):
        semantic_shift(GRID["pick_nominal"], (0.0, 0.0, 0.02), None)
    assert valid_error_types(GRID["pick_nominal"]) == ("gripper", "pose")
    assert valid_error_types(GRID["push_distractor"]) == ("pose", "semantic")
    assert valid_error_types(GRID["stack_nominal"]) == ("gripper", "pose")


@pytest.mark.parametrize("field, value, message", [
    ("error_fraction", 1.5, "error_fraction must be in [0, 1], got 1.5"),
    ("pose_magnitude", (0.06, 0.03), "pose_magnitude must satisfy 0 < min <= max, got (0.06, 0.03)"),
    ("error_hold", 0, "error_hold must be >= 1, got 0"),
    ("episodes_per_shard", 0, "episodes_per_shard must be >= 1, got 0"),
    ("error_types", (), "error_types must name at least one error type"),
    ("error_types", ("pose", "pose"), "error_types must not repeat a type"),
])
def test_config_errors_name_the_field_and_value(field, value, message):
    with pytest.raises(ValueError, match=re.escape(message)):
        ECGenConfig(**{field: value})


def test_check_spec_fails_before_generation_and_writes_nothing(tmp_path, monkeypatch):
    out = tmp_path / "out"
    with pytest.raises(ValueError, match=r"setting 'pick_nominal': none of error_types \['semantic'\]"):
        generate([GRID["pick_nominal"]], 2, ECGenConfig(error_types=("semantic",)), out, progress=False)
    monkeypatch.delitem(ecgen.TASK_PLANS, "push_cube")
    with pytest.raises(ValueError, match="task plan: no plan for family 'push_cube'"):
        generate([GRID["pick_nominal"], GRID["push_nominal"]], 2, ECGenConfig(), out, progress=False)
    assert not out.exists()
    # a clean-only run needs no valid error type
    check_spec(ECGenConfig(error_types=("semantic",), error_fraction=0.0), [GRID["pick_nominal"]])


def test_error_types_cover_every_family():
    for family in TASK_PLANS:
        sites = ecgen.ERROR_SITES[family]
        assert set(sites) == set(ERROR_TYPES)
        assert all(0 <= j < len(TASK_PLANS[family]) for js in sites.values() for j in js)


# --- real generation (ManiSkill, CPU) -------------------------------------------------------------

SIM_CFG = ECGenConfig(error_fraction=1.0, episodes_per_shard=3, seed=1)


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    out = tmp_path_factory.mktemp("ecgen")
    setting = GRID["pick_distractor"]
    stats = generate([setting], 6, SIM_CFG, out, workers=2, progress=False)
    return setting, out, stats


@pytest.mark.sim
def test_generation_labels_follow_the_rule_and_reload_identically(generated):
    setting, out, stats = generated
    assert [s.shard for s in stats] == [0, 1] and sum(s.attempts for s in stats) == 6
    episodes = load_ecgen(out)
    assert len(episodes) == sum(s.kept for s in stats) > 0
    recovered = [e for e in episodes if e.error is not None]
    assert recovered, "no successful recovery in the run"
    for e in episodes:
        T = len(e.actions)
        assert e.obs.shape == (T + 1, 32) and e.actions.shape == (T, 4) and e.success
        assert len(e.thoughts) == len(e.subtasks) == len(e.status) == len(e.action_mask) == T
        kinds = [w["kind"] for w in e.waypoints]
        np.testing.assert_array_equal(e.status, status_labels(e.segment, kinds))
        in_error = np.array([kinds[i] == "error" for i in e.segment])
        np.testing.assert_array_equal(e.action_mask, np.where(in_error, 0.0, 1.0))
        assert e.plan == TASK_PLANS["pick_cube"] and e.instruction == setting.instruction
        if e.error is None:
            assert not in_error.any() and ERROR not in e.status
            continue
        # Error labels: exactly the last ERROR_STEPS steps of the error segment, after the Initial steps
        steps = np.flatnonzero(in_error)
        assert steps.size > 0 and np.all(np.diff(steps) == 1)
        want = set(steps[-ERROR_STEPS:].tolist()) - set(range(INITIAL_STEPS))
        assert set(np.flatnonzero(e.status == ERROR).tolist()) == want
        assert e.segment[-1] > e.error["j"] + (e.error["type"] != "semantic")  # reached w_j again
        for t in want:
            assert e.thoughts[t].endswith("reflect : " + e.error["reflection"])


@pytest.mark.sim
def test_files_hold_the_documented_datasets(generated):
    setting, out, _ = generated
    episodes = iter(load_ecgen(out))
    for k in (0, 1):
        paths = shard_paths(out, setting, k)
        meta = json.loads(paths["json"].read_text())
        assert meta["secl"]["family"] == "pick_cube" and meta["secl"]["shard"] == k
        with h5py.File(paths["h5"], "r") as f:
            for ep in meta["episodes"]:
                g, e = f[f"traj_{ep['episode_id']}"], next(episodes)
                assert g["secl_status"].dtype == np.int8 and g["secl_action_mask"].dtype == np.float32
                assert g["secl_segment"].dtype == np.int16 and g["secl_thought_id"].dtype == np.int16
                np.testing.assert_array_equal(g["secl_status"][()], e.status)
                np.testing.assert_array_equal(g["secl_action_mask"][()], e.action_mask)
                np.testing.assert_array_equal(g["obs"][()], e.obs)
                ids = g["secl_thought_id"][()]
                assert [None if i < 0 else ep["secl"]["thoughts"][i] for i in ids] == list(e.thoughts)
                assert (ids >= 0).tolist() == [s != NORMAL for s in e.status]


@pytest.mark.sim
def test_rerun_skips_finished_shards(generated):
    setting, out, _ = generated
    mtimes = {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()}
    again = generate([setting], 6, SIM_CFG, out, workers=2, progress=False)
    assert all(s.skipped for s in again)
    assert {p: p.stat().st_mtime_ns for p in out.rglob("*") if p.is_file()} == mtimes
    with pytest.raises(ValueError, match="different setting, config or episode count"):
        generate([setting], 6, SIM_CFG.model_copy(update={"seed": 2}), out, workers=1, progress=False)


@pytest.mark.sim
def test_failed_episodes_are_counted_and_not_written(tmp_path):
    # 6 control steps cannot even reach above the cube: every attempt fails
    setting = Setting(name="pick_too_short", family="pick_cube", env_kwargs={"distractor": True},
                      max_episode_steps=6, seed=GRID["pick_distractor"].seed)
    [stats] = generate([setting], 2, SIM_CFG, tmp_path, workers=1, progress=False)
    assert (stats.attempts, stats.kept, stats.failed) == (2, 0, 2) and stats.reasons == {"task_failed": 2}
    paths = shard_paths(tmp_path, setting, 0)
    assert paths["done"].exists() and json.loads(paths["json"].read_text())["episodes"] == []
    with h5py.File(paths["h5"], "r") as f:
        assert len(f.keys()) == 0
    assert load_ecgen(tmp_path) == []
