"""The env factory, observation, wrappers, experts and demos on real ManiSkill simulation (CPU)."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

import envs  # noqa: F401  (Vulkan/asset env before ManiSkill)
from envs.demos import load_demos, record_demos
from envs.experts import make_expert
from envs.factory import make_env, resolve_backend
from envs.observation import LAYOUT, STATE_DIM
from envs.rollout import run_episode
from envs.settings import Setting, WrapperSpec, load_grid
from envs.wrappers import ActionDisturbance

SMOKE = load_grid("smoke")


def _actions(n: int, seed: int = 0) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.rand((n, 1, 4), generator=g) * 2 - 1


def _rollout(env: gym.Env, seed: int, actions: torch.Tensor) -> torch.Tensor:
    obs, _ = env.reset(seed=seed)
    out = [obs]
    for a in actions:
        obs, *_ = env.step(a)
        out.append(obs)
    return torch.cat(out)


def test_num_envs_above_one_needs_the_gpu():
    with pytest.raises(ValueError, match="num_envs=4 needs the GPU"):
        resolve_backend("cpu", 4)
    assert resolve_backend("cpu", 1) == resolve_backend("auto", 1) == "physx_cpu"
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="needs CUDA"):
            resolve_backend("gpu", 1)


@pytest.mark.sim
def test_smoke_setting_gives_finite_32d_batched_obs():
    setting = SMOKE["pick_nominal"]
    env = make_env(setting)
    try:
        obs, info = env.reset(seed=0)
        assert obs.shape == (1, STATE_DIM) and obs.dtype == torch.float32
        for a in _actions(5):
            obs, reward, terminated, truncated, info = env.step(a)
        assert torch.isfinite(obs).all()
        assert info["success"].shape == (1,) and info["success"].dtype == torch.bool
        # layout invariants: the difference slots are differences of the position slots
        o = obs[0]
        torch.testing.assert_close(o[LAYOUT["object_minus_tcp"]], o[LAYOUT["object_pos"]] - o[LAYOUT["tcp_pos"]])
        torch.testing.assert_close(o[LAYOUT["target_minus_object"]], o[LAYOUT["target_pos"]] - o[LAYOUT["object_pos"]])
        assert 0.0 <= float(o[LAYOUT["gripper_opening"]]) <= 1.0
        assert float(o[LAYOUT["cube_half_size"]]) == pytest.approx(0.02)
        assert float(o[LAYOUT["has_secondary"]]) == 0.0
    finally:
        env.close()


@pytest.mark.sim
def test_time_limit_comes_from_the_setting():
    env = make_env(Setting(name="short", family="push_cube", max_episode_steps=3))
    try:
        env.reset(seed=0)
        truncated = [bool(env.step(torch.zeros(1, 4))[3][0]) for _ in range(3)]
        assert truncated == [False, False, True]
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.parametrize("family,builtin", [("pick_cube", "PickCube-v1"), ("stack_cube", "StackCube-v1")])
def test_nominal_variant_is_the_builtin_task(family, builtin):
    """Same seed, same actions -> bit-identical ManiSkill observations."""
    kwargs = dict(obs_mode="state", control_mode="pd_ee_delta_pos", sim_backend="physx_cpu")
    ours, theirs = gym.make(Setting(name="n", family=family).env_id, **kwargs), gym.make(builtin, **kwargs)
    try:
        actions = _actions(4)
        assert torch.equal(_rollout(ours, 3, actions), _rollout(theirs, 3, actions))
    finally:
        ours.close()
        theirs.close()


@pytest.mark.sim
def test_seeded_resets_reproduce_bit_identically():
    setting = SMOKE["pick_small_cube_disturbed"]  # includes the seeded action disturbance
    actions = _actions(8)
    env = make_env(setting)
    try:
        first, again, other = _rollout(env, 5, actions), _rollout(env, 5, actions), _rollout(env, 6, actions)
    finally:
        env.close()
    fresh_env = make_env(setting)
    try:
        fresh = _rollout(fresh_env, 5, actions)
    finally:
        fresh_env.close()
    assert torch.equal(first, again) and torch.equal(first, fresh)
    assert not torch.equal(first[0], other[0])


@pytest.mark.sim
def test_observation_noise_is_seeded_and_has_the_set_scale():
    noisy = Setting(name="noisy", family="push_cube",
                    wrappers=[WrapperSpec(name="observation_noise", kwargs={"std": 0.01})])
    clean_env, noisy_env = make_env(Setting(name="clean", family="push_cube")), make_env(noisy)
    try:
        clean = clean_env.reset(seed=1)[0]
        a, b = noisy_env.reset(seed=1)[0], noisy_env.reset(seed=1)[0]
    finally:
        clean_env.close()
        noisy_env.close()
    assert torch.equal(a, b)
    assert 0.005 < float((a - clean).std()) < 0.02  # 32 draws of N(0, 0.01^2)


@pytest.mark.sim
def test_action_disturbance_rate_and_seeding():
    env = ActionDisturbance(make_env(SMOKE["pick_nominal"]), prob=0.05, magnitude=0.1)
    try:
        action = torch.zeros(1, 4)

        def disturbed_steps(seed: int, n: int) -> torch.Tensor:
            env.reset(seed=seed)
            return torch.stack([(env.disturb(action) != action).any() for _ in range(n)])

        hits = disturbed_steps(0, 4000)
        # Binomial(4000, 0.05): mean 200, sd 13.8; +-5 sd keeps this from flaking
        assert 131 <= int(hits.sum()) <= 269
        assert torch.equal(hits, disturbed_steps(0, 4000))
        assert not torch.equal(hits, disturbed_steps(1, 4000))
        noise = torch.stack([env.disturb(action)[0] for _ in range(2000)])
        assert float(noise.abs().max()) <= 0.1 + 1e-6
        # real steps report which actions were disturbed
        env.reset(seed=0)
        flags = [bool(env.step(action)[4]["action_disturbed"][0]) for _ in range(40)]
        env.reset(seed=0)
        assert flags == [bool(env.step(action)[4]["action_disturbed"][0]) for _ in range(40)]
    finally:
        env.close()


@pytest.mark.sim
def test_distractor_fills_the_secondary_slot_and_is_reported():
    env = make_env(Setting(name="d", family="pick_cube", env_kwargs={"distractor": True}))
    try:
        obs, info = env.reset(seed=2)
        assert float(obs[0, LAYOUT["has_secondary"]]) == 1.0
        secondary = obs[0, LAYOUT["secondary_minus_tcp"]] + obs[0, LAYOUT["tcp_pos"]]
        primary = obs[0, LAYOUT["object_pos"]]
        assert float(torch.linalg.norm(secondary[:2] - primary[:2])) > 0.05
        assert not bool(info["distractor_moved"][0])
    finally:
        env.close()


@pytest.mark.sim
def test_expert_solves_nominal_pick_and_names_its_subtasks():
    setting = SMOKE["pick_nominal"]
    expert = make_expert("pick_cube")
    env = make_env(setting)
    subtasks: list[str] = []

    def act(e, _obs):
        a = expert.act(e)
        subtasks.append(expert.current_subtask)
        assert a.shape == (1, 4) and float(a.abs().max()) <= 1.0
        return a

    try:
        result = run_episode(env, act, seed=0, on_reset=expert.reset)
    finally:
        env.close()
    assert result.success and result.steps < setting.max_episode_steps
    assert [w.subtask for w in expert.waypoints] == ["reach above cube", "descend", "grasp", "carry to goal"]
    assert list(dict.fromkeys(subtasks)) == [w.subtask for w in expert.waypoints]


@pytest.mark.sim
def test_expert_without_grasp_fails():
    """The waypoints drive the behaviour: suppressing the gripper change makes the expert fail."""
    import dataclasses

    expert = make_expert("pick_cube")
    env = make_env(SMOKE["pick_nominal"])

    def sabotage(e):
        expert.reset(e)
        expert.waypoints = [dataclasses.replace(w, gripper="open") for w in expert.waypoints]

    try:
        result = run_episode(env, lambda e, _o: expert.act(e), seed=0, on_reset=sabotage)
    finally:
        env.close()
    assert not result.success


@pytest.mark.sim
def test_record_demos_round_trip(tmp_path):
    setting = SMOKE["pick_nominal"]
    path = record_demos(setting, n_episodes=2, out_dir=tmp_path, seed=0)
    assert path.exists() and path.with_suffix(".json").exists()
    episodes = load_demos(path)
    assert len(episodes) == 2
    for ep in episodes:
        t = ep.actions.shape[0]
        assert ep.obs.shape == (t + 1, STATE_DIM) and ep.obs.dtype == np.float32
        assert ep.actions.shape == (t, 4) and ep.actions.dtype == np.float32
        assert ep.success and ep.setting == setting.name and ep.family == "pick_cube"
        assert ep.instruction == setting.instruction
    # replaying the recorded actions from the recorded seed reproduces the recorded states
    env = make_env(setting)
    try:
        ep = episodes[0]
        replayed = _rollout(env, ep.seed, torch.from_numpy(ep.actions)[:, None])
    finally:
        env.close()
    np.testing.assert_array_equal(replayed.numpy(), ep.obs)


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA for ManiSkill's GPU simulator")
def test_gpu_backend_batches_envs():
    env = make_env(Setting(name="g", family="pick_cube", env_kwargs={"distractor": True}), backend="gpu", num_envs=4)
    try:
        obs, info = env.reset(seed=0)
        assert obs.shape == (4, STATE_DIM) and info["success"].shape == (4,)
        obs, *_ = env.step(torch.zeros(4, 4, device=obs.device))
        assert torch.isfinite(obs).all()
    finally:
        env.close()


def _expert_trace(setting: Setting, seeds: list[int]) -> tuple[list[torch.Tensor], int]:
    """Per-step (obs, success, grasp flag) of the scripted expert, and how many steps it held the
    cube; at every step the grasp test and base-frame pose must equal ManiSkill's own methods'."""
    from mani_skill.agents.controllers.pd_ee_pose import PDEEPosController
    from mani_skill.agents.robots.panda.panda import Panda

    expert, env = make_expert(setting.family), make_env(setting)
    trace, held = [], 0
    deltas = torch.Generator().manual_seed(0)  # the same arbitrary IK targets in every run
    try:
        for seed in seeds:
            obs, _ = env.reset(seed=seed)
            expert.reset(env)
            done = False
            while not done:
                obs, _, terminated, truncated, info = env.step(expert.act(env))
                base = env.unwrapped
                agent, cube = base.agent, base.cubeA if setting.family == "stack_cube" else base.cube
                grasped = agent.is_grasping(cube)
                assert torch.equal(grasped, Panda.is_grasping(agent, cube))
                arm = agent.controller.controllers["arm"]
                at_base = PDEEPosController.ee_pose_at_base.fget(arm)
                assert torch.equal(arm.ee_pose_at_base.raw_pose, at_base.raw_pose)
                delta = torch.rand(1, 3, generator=deltas) * 0.2 - 0.1  # an arbitrary action, both ways
                assert torch.equal(arm.compute_target_pose(at_base, delta).raw_pose,
                                   PDEEPosController.compute_target_pose(arm, at_base, delta).raw_pose)
                held += int(grasped.any())
                trace += [obs, info["success"], grasped]
                done = bool(terminated[0]) or bool(truncated[0])
    finally:
        env.close()
    return trace, held


def test_lean_pose_product_is_maniskills_bit_for_bit():
    """envs.lean.pose_product against ManiSkill's Pose.__mul__ on random poses, both quaternion
    signs (the standardisation) and translation-only poses (the controller's delta)."""
    from mani_skill.utils.structs import Pose

    from envs.lean import pose_product

    g = torch.Generator().manual_seed(0)
    q = torch.nn.functional.normalize(torch.randn(400, 4, generator=g), dim=1)
    raw = torch.cat([torch.randn(400, 3, generator=g), q], 1)
    raw[:50, 3:] = torch.tensor([1.0, 0.0, 0.0, 0.0])  # translation-only poses
    assert (raw[:, 3] < 0).any() and (raw[:, 3] > 0).any()
    for a, b in zip(raw[:200], raw[200:].flip(0)):
        for x, y in ((a, b), (b, a)):
            want = (Pose(raw_pose=x[None].clone()) * Pose(raw_pose=y[None].clone())).raw_pose[0]
            got = torch.from_numpy(pose_product(x.numpy(), y.numpy()))
            assert torch.equal(got, want), (x, y, got - want)
    with pytest.raises(TypeError, match="float32"):
        pose_product(raw[0].double().numpy(), raw[1].numpy())


@pytest.mark.sim
@pytest.mark.parametrize("name", ["pick_nominal", "stack_nominal"])
def test_lean_fast_paths_change_nothing(name, monkeypatch):
    """envs.lean's controller and grasp test give bit-identical episodes to ManiSkill's own code."""
    from envs import lean

    setting = load_grid("default")[name]
    env = make_env(setting)
    try:
        assert isinstance(env.unwrapped.agent, lean.LeanGrasp)
        assert type(env.unwrapped.agent.controller.controllers["arm"]) is lean.LeanEEPosController
    finally:
        env.close()
    fast, held = _expert_trace(setting, [0, 1])
    assert held > 5  # the expert held the cube, so the full grasp test ran too
    monkeypatch.setattr(lean, "adopt", lambda agent: None)
    plain, _ = _expert_trace(setting, [0, 1])
    assert len(fast) == len(plain) and all(torch.equal(a, b) for a, b in zip(fast, plain))


@pytest.mark.sim
@pytest.mark.parametrize("name", ["pick_nominal", "push_nominal", "pull_nominal"])
def test_the_goal_check_at_a_recorded_state_is_the_tasks_own_success(name):
    """`envs.goals.success_at` on each recorded state of an expert episode gives the success the
    env reported at that step; the same state with the goal moved away is no success."""
    from envs import goals

    setting = load_grid("default")[name]
    env, expert = make_env(setting, backend="cpu"), make_expert(setting.family)
    try:
        obs, _ = env.reset(seed=setting.seed + 3)
        expert.reset(env)
        states, reported, done = [env.unwrapped.get_state()[0].numpy().copy()], [False], False
        while not done:
            obs, _, term, trunc, info = env.step(expert.act(env))
            states.append(env.unwrapped.get_state()[0].numpy().copy())
            reported.append(bool(info["success"][0]))
            done = bool(term[0]) or bool(trunc[0])
        goal = obs[0, LAYOUT["target_pos"]].numpy()
        assert reported[-1], "the expert should solve this seed"
        assert [goals.success_at(env, setting.family, s, goal) for s in states] == reported
        assert not goals.success_at(env, setting.family, states[-1], goal + np.array([0.0, 0.15, 0.0]))
    finally:
        env.close()


@pytest.mark.sim
@pytest.mark.parametrize("name", ["pick_wide_spawn_heavy", "pick_large_cube_noisy", "push_tight_goal",
                                  "push_wide_spawn_disturbed", "pull_nominal"])
def test_every_goal_a_setting_draws_lies_in_its_goal_support(name):
    from envs import goals

    setting = load_grid("default")[name]
    env = make_env(setting, backend="cpu")
    try:
        for i in range(12):
            env.reset(seed=setting.seed + i)
            truth = goals.task_goal(env, setting.family)
            assert goals.inside_support(env, setting.family, truth)
        lo, hi = goals.goal_support(env, setting.family)
        assert not goals.inside_support(env, setting.family, hi + 0.02)
    finally:
        env.close()
