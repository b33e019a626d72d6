"""`envs.subtasks`: the subtask a state is in, and EC-Gen-style labels for the policy's own episodes."""
from __future__ import annotations

import numpy as np
import pytest

from envs.ecgen import TASK_PLANS
from envs.observation import LAYOUT
from envs.subtasks import LABELLED_FAMILIES, state_labels, subtask_of
from envs.thoughts import INITIAL, NEW_SUBTASK, NORMAL, Memory, apply_thought

H = 0.02


def state(tcp=(0.0, 0.0, 0.1), obj=(0.0, 0.0, H), target=(0.1, 0.0, H), grasped=False, opening=1.0,
          tolerance=0.033) -> np.ndarray:
    s = np.zeros(32, np.float32)
    tcp, obj, target = (np.asarray(v, np.float32) for v in (tcp, obj, target))
    s[LAYOUT["tcp_pos"]], s[LAYOUT["object_pos"]], s[LAYOUT["target_pos"]] = tcp, obj, target
    s[LAYOUT["object_minus_tcp"]], s[LAYOUT["target_minus_object"]] = obj - tcp, target - obj
    s[LAYOUT["is_grasped"]], s[LAYOUT["gripper_opening"]] = float(grasped), opening
    s[LAYOUT["cube_half_size"]], s[LAYOUT["goal_tolerance"]] = H, tolerance
    return s


def test_stacking_states_name_the_subtask_an_expert_would_be_in():
    place = (0.1, 0.0, 3 * H)                                   # cube A's centre resting on cube B
    assert subtask_of("stack_cube", state(tcp=(-0.1, 0.0, 0.1), target=place)) == "reach above cube A"
    assert subtask_of("stack_cube", state(tcp=(0.0, 0.0, 0.05), target=place)) == "descend"
    assert subtask_of("stack_cube", state(tcp=(0.0, 0.0, H), target=place)) == "grasp"
    assert subtask_of("stack_cube", state(tcp=(0.0, 0.0, 0.05), target=place, opening=0.0)) == "reach above cube A"
    held = dict(grasped=True, opening=0.4)
    assert subtask_of("stack_cube", state(tcp=(0.0, 0.0, H), obj=(0.0, 0.0, H), target=place, **held)) == "lift"
    assert subtask_of("stack_cube", state(tcp=(0.0, 0.0, 0.11), obj=(0.0, 0.0, 0.11), target=place, **held)) == \
        "move above cube B"
    # clear of cube B's top (by one half-size) and 2.5 cm off in xy: aligning, not lifting (a policy's own
    # carry height; 'lift' here left a reasoner that tracks the state stuck on 'lift' with the cube held)
    near = (0.085, 0.02, 3 * H + 0.025)
    assert subtask_of("stack_cube", state(tcp=near, obj=near, target=place, **held)) == "move above cube B"
    low = (0.085, 0.02, 3 * H + 0.015)
    assert subtask_of("stack_cube", state(tcp=low, obj=low, target=place, **held)) == "lift"
    # 1.2 cm off, above cube B: within half the task's tolerance (3.3 cm), so lowered, not aligned further
    off = (0.1 - 0.012, 0.0, 3 * H + 0.03)
    assert subtask_of("stack_cube", state(tcp=off, obj=off, target=place, **held)) == "lower onto cube B"
    # W_base's hover: cube A aligned above cube B, 3 cm too high
    hover = (0.1, 0.005, 3 * H + 0.03)
    assert subtask_of("stack_cube", state(tcp=hover, obj=hover, target=place, **held)) == "lower onto cube B"
    assert subtask_of("stack_cube", state(tcp=place, obj=place, target=place, **held)) == "release"
    assert subtask_of("stack_cube", state(tcp=(0.1, 0.0, 0.12), obj=place, target=place)) == "retreat"


def test_pick_push_and_pull_states():
    assert subtask_of("pick_cube", state(tcp=(-0.1, 0.0, 0.1))) == "reach above cube"
    assert subtask_of("pick_cube", state(tcp=(0.0, 0.0, 0.05))) == "descend"
    assert subtask_of("pick_cube", state(tcp=(0.0, 0.0, H))) == "grasp"
    assert subtask_of("pick_cube", state(grasped=True)) == "carry to goal"
    # push: goal at +x, so the TCP starts on the -x side of the cube
    assert subtask_of("push_cube", state(tcp=(0.05, 0.0, H))) == "reach behind cube"
    assert subtask_of("push_cube", state(tcp=(-0.04, 0.0, 0.09))) == "lower"
    assert subtask_of("push_cube", state(tcp=(-0.03, 0.0, H))) == "push to goal"
    # pull: goal at -x, so the TCP starts on the +x side
    pull = dict(target=(-0.1, 0.0, H))
    assert subtask_of("pull_cube", state(tcp=(-0.05, 0.0, H), **pull)) == "reach beyond cube"
    assert subtask_of("pull_cube", state(tcp=(0.04, 0.0, 0.09), **pull)) == "lower"
    assert subtask_of("pull_cube", state(tcp=(0.03, 0.0, H), **pull)) == "pull to goal"
    with pytest.raises(ValueError, match="no state labeller for family 'open_drawer'"):
        subtask_of("open_drawer", state())


@pytest.mark.parametrize("family", LABELLED_FAMILIES)
def test_every_state_gets_a_subtask_of_its_family_plan(family):
    rng = np.random.default_rng(0)
    for _ in range(300):
        s = state(tcp=rng.uniform(-0.15, 0.15, 3), obj=rng.uniform(-0.1, 0.1, 3), target=rng.uniform(-0.1, 0.1, 3),
                  grasped=bool(rng.integers(2)), opening=float(rng.uniform()))
        assert subtask_of(family, s) in TASK_PLANS[family]


def test_labels_fire_at_decision_steps_only_and_build_the_memory_inference_would_hold():
    place = (0.1, 0.0, 3 * H)
    far, above, low = state(tcp=(-0.1, 0.0, 0.1), target=place), state(tcp=(0.0, 0.0, 0.05), target=place), \
        state(tcp=(0.0, 0.0, H), target=place)
    obs = np.stack([far] * 6 + [above] * 3 + [low] * 7)            # 16 observations, 15 actions
    status, thoughts = state_labels("stack_cube", obs, 15, execute=4)
    assert status[0] == INITIAL and thoughts[0].startswith("plan : reach above cube A ;")
    # the state reaches 'descend' at step 6, a decision is next made at step 8; 'grasp' at 9, decided at 12
    assert [t for t in range(15) if status[t] == NEW_SUBTASK] == [8, 12]
    assert thoughts[8] == "now : descend" and thoughts[12] == "now : grasp"
    assert all(status[t] == NORMAL and thoughts[t] is None for t in range(15) if t not in (0, 8, 12))
    memory = Memory()
    for t in range(15):
        memory = apply_thought(memory, int(status[t]), thoughts[t])
        if t % 4 == 0:
            assert memory.now == subtask_of("stack_cube", obs[t])
    with pytest.raises(ValueError, match="execute must be > 0, got 0"):
        state_labels("stack_cube", obs, 15, execute=0)


@pytest.mark.sim
@pytest.mark.parametrize("name", ["pick_nominal", "push_nominal", "pull_nominal", "stack_nominal"])
def test_along_the_scripted_experts_episodes_the_labels_follow_the_experts_plan(name):
    """On the expert's own episodes, the state's subtask is the expert's current one, or the one just
    before or after it (the two change a step or a tolerance apart), and runs through the plan in order
    (once back a step at most: cube A drifting out of alignment while it is lowered)."""
    import envs  # noqa: F401  (Vulkan/asset env before ManiSkill)
    from envs.experts import make_expert
    from envs.factory import make_env
    from envs.rollout import run_episode
    from envs.settings import load_grid

    setting = {s.name: s for s in load_grid("default").settings}[name]
    plan = TASK_PLANS[setting.family]
    env = make_env(setting, backend="cpu")
    agree = []
    try:
        for seed in range(2):
            expert, seen = make_expert(setting.family), []

            def act(e, obs, expert=expert, seen=seen):
                action = expert.act(e)
                labelled = subtask_of(setting.family, obs[0].numpy())
                seen.append((plan.index(expert.current_subtask), plan.index(labelled)))
                return action

            assert run_episode(env, act, seed=seed, on_reset=expert.reset).success
            assert all(abs(e - s) <= 1 for e, s in seen), seen
            agree += [e == s for e, s in seen]
            labelled = [s for _, s in seen]
            firsts = list(dict.fromkeys(labelled))
            assert firsts == sorted(firsts), str(labelled)                        # first reached in plan order
            assert sum(b < a for a, b in zip(labelled, labelled[1:])) <= 1, str(labelled)
        assert np.mean(agree) >= 0.6
    finally:
        env.close()
