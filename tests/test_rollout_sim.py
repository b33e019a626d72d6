"""Measure and collect with the committed smoke policy in real ManiSkill simulation."""
from __future__ import annotations

import numpy as np
import pytest

from envs.settings import load_grid
from sentinel import workers
from sentinel.config import NO_STATE_LABELS, CollectConfig, RolloutConfig
from sentinel.overrides import section

pytestmark = pytest.mark.sim
# the strategies alone, no failures for the reasoner: the collect fields that turn the state labels off
UNLABELLED = section(NO_STATE_LABELS, "collect")


@pytest.fixture(scope="module")
def pick():
    return load_grid("smoke")["pick_nominal"]


def test_measure_is_reproducible(smoke_checkpoint, pick):
    a = workers.measure_setting(smoke_checkpoint, pick, 4)
    b = workers.measure_setting(smoke_checkpoint, pick, 4)
    assert (a.successes, a.episodes, a.mean_steps) == (b.successes, b.episodes, b.mean_steps)
    assert 0 < a.mean_steps <= pick.max_episode_steps


def test_multi_attempt_keeps_only_successes_from_starts_that_vary(smoke_checkpoint, pick):
    cfg = CollectConfig(strategy="multi_attempt", starts=6, attempts=3, temperature=1.5, budget=100, hindsight=0,
                        **UNLABELLED)
    st = workers.collect_setting(smoke_checkpoint, pick, cfg)
    assert st.always_success_starts + st.never_success_starts + round(st.varying_start_fraction * st.starts) == 6
    by_start: dict[int, int] = {}
    for r in st.rollouts:
        assert r.success and r.obs.shape == (r.steps + 1, 32) and r.actions.shape == (r.steps, 4)
        by_start[r.env_seed] = by_start.get(r.env_seed, 0) + 1
    # a kept start succeeded on some attempts but not all
    assert all(1 <= n < cfg.attempts for n in by_start.values())
    assert len(by_start) == round(st.varying_start_fraction * st.starts)


def test_advantage_keeps_every_attempt_of_varying_starts_with_centred_advantages(smoke_checkpoint, pick):
    """The same attempts as multi_attempt (same seeds), plus the failures of the starts that vary."""
    cfg = CollectConfig(strategy="multi_attempt", starts=6, attempts=3, temperature=1.5, budget=100, hindsight=0,
                        **UNLABELLED)
    ma = workers.collect_setting(smoke_checkpoint, pick, cfg)
    st = workers.collect_setting(smoke_checkpoint, pick, cfg.model_copy(update={"strategy": "advantage"}))
    assert st.successes == ma.successes and st.varying_start_fraction == ma.varying_start_fraction
    assert st.attempts == ma.attempts == 3
    assert [(r.env_seed, r.sampler_seed) for r in st.rollouts if r.success] == \
        [(r.env_seed, r.sampler_seed) for r in ma.rollouts]
    assert st.kept == 3 * len({r.env_seed for r in ma.rollouts}) and st.kept_failures == st.kept - ma.kept
    by_start: dict[int, list] = {}
    for r in st.rollouts:
        by_start.setdefault(r.env_seed, []).append(r)
    for rs in by_start.values():
        rate = sum(r.success for r in rs) / len(rs)
        assert len(rs) == 3 and 0 < rate < 1
        assert all(r.advantage == pytest.approx(float(r.success) - rate) for r in rs)


def test_paper_strategy_keeps_every_success_up_to_budget(smoke_checkpoint, pick, tmp_path):
    cfg = CollectConfig(strategy="successes", starts=3, attempts=2, budget=3, hindsight=0, **UNLABELLED)
    st = workers.collect_setting(smoke_checkpoint, pick, cfg)
    assert st.kept == min(3, st.successes) and st.varying_start_fraction is None
    path = workers.save_rollouts(st.rollouts, tmp_path / "d.npz")
    back = workers.load_rollouts(path)
    assert [r.env_seed for r in back] == [r.env_seed for r in st.rollouts]
    for a, b in zip(back, st.rollouts):
        assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)


def test_relabelled_failures_are_task_confirmed_in_support_and_their_placebo_matches_them():
    """Collection with hindsight on a setting where the smoke policy often lifts the cube but misses
    the 1 cm goal: each relabelled episode is one of the failed attempts, cut no longer than it ran,
    at a goal inside the setting's support; the placebo relabels the same attempts, cut at the same
    steps, with other goals; no simulator state leaves the worker."""
    from envs import goals
    from envs.factory import make_env
    from envs.observation import LAYOUT

    setting = load_grid("default")["pick_tight_goal"]
    cfg = CollectConfig(strategy="multi_attempt", starts=4, attempts=2, budget=100, hindsight=6)
    st = workers.collect_setting("tests/data/smoke_policy", setting, cfg)
    pl = workers.collect_setting("tests/data/smoke_policy", setting, cfg.model_copy(update={"hindsight_placebo": True}))
    failed = {s for s, _, ok in st.episodes if not ok}
    real = [r for r in st.rollouts if r.relabelled]
    assert 1 <= len(real) <= 6 and st.relabelled == len(real)
    assert all(r.states is None for r in st.rollouts + pl.rollouts)
    env = make_env(setting, backend="cpu")
    try:
        for r in real:
            assert r.env_seed in failed and r.success and 4 <= r.steps <= setting.max_episode_steps
            assert goals.inside_support(env, "pick_cube", np.median(r.obs[:, LAYOUT["target_pos"]], axis=0))
    finally:
        env.close()
    fake = [r for r in pl.rollouts if r.relabelled]
    key = lambda r: (r.env_seed, r.sampler_seed, r.steps)  # noqa: E731
    assert [key(r) for r in fake] == [key(r) for r in real]
    tgt = LAYOUT["target_pos"]
    assert all(np.linalg.norm(f.obs[0, tgt] - r.obs[0, tgt]) > 0.01 for f, r in zip(fake, real))


@pytest.mark.parametrize("name", ["stack_nominal", "pick_nominal"])
def test_a_reset_to_a_recorded_state_gives_back_that_state_and_its_observation(name):
    """`EnvBatch.reset(..., states)`: the scene is put back into a state recorded mid-episode (the
    expert holding or placing the cube), and the observation the policy then sees is the one
    recorded at that step, the is-grasped entry included."""
    import torch

    from envs.experts import make_expert
    from envs.factory import make_env
    from sentinel.rollout import EnvBatch, StartState

    setting = load_grid("default")[name]
    env, expert = make_env(setting, backend="cpu"), make_expert(setting.family)
    try:
        obs, _ = env.reset(seed=setting.seed + 1)
        expert.reset(env)
        seen, states = [obs[0].numpy().copy()], [env.unwrapped.get_state()[0].numpy().copy()]
        for _ in range(30):
            obs, *_ = env.step(expert.act(env))
            seen.append(obs[0].numpy().copy())
            states.append(env.unwrapped.get_state()[0].numpy().copy())
        t = next(i for i in range(len(seen)) if seen[i][16] > 0.5)  # the first step the expert holds the cube
        batch = EnvBatch([env])
        got = batch.reset([setting.seed + 7], [StartState(states[t], True)])
        np.testing.assert_allclose(env.unwrapped.get_state()[0].numpy(), states[t], atol=1e-6)
        np.testing.assert_allclose(got[0].numpy(), seen[t], atol=1e-5)
        plain = batch.reset([setting.seed + 1])
        assert float(plain[0, 16]) == 0.0 and not torch.allclose(plain[0], got[0])
    finally:
        env.close()


def test_the_reverse_curriculum_restarts_from_points_of_the_policys_own_successes(smoke_checkpoint):
    setting = load_grid("default")["stack_nominal"]
    cfg = CollectConfig(strategy="multi_attempt", starts=4, attempts=2, budget=100, hindsight=0, reverse_starts=3)
    st = workers.collect_setting(smoke_checkpoint, setting, cfg)
    plain = workers.collect_setting(smoke_checkpoint, setting, cfg.model_copy(update={"reverse_starts": 0}))
    assert st.successes == plain.successes and st.starts == plain.starts == 4   # the same attempts first
    succeeded = {s for s, _, ok in plain.episodes if ok}
    branched = [r for r in st.rollouts if r.start_step > 0]
    assert st.branched == len(branched) and all(r.states is None for r in st.rollouts)
    extra = len(st.episodes) - len(plain.episodes)
    assert extra == min(3, 3 * len(succeeded)) * cfg.attempts or not succeeded   # 3 points x 2 attempts
    for r in branched:
        assert r.success and r.env_seed in succeeded
        assert r.start_step + r.steps <= setting.max_episode_steps


def test_failure_branches_replay_the_failure_to_the_branch_step_then_sample_afresh(smoke_checkpoint):
    from sentinel.rollout import run_episodes

    setting = load_grid("default")["stack_nominal"]
    rollout = RolloutConfig()
    policy = workers.deployed_policy(smoke_checkpoint)
    cfg = CollectConfig(strategy="multi_attempt", starts=4, attempts=2, budget=100, hindsight=0, branch_failures=2)
    seeds, atts = [setting.seed + i for i in range(4) for _ in range(2)], [0, 1] * 4
    with workers.env_batch(setting, rollout, 8) as envs:
        ctl = workers.controller(policy, setting, rollout)
        rolls = run_episodes(envs, ctl, setting, seeds, atts, record=True)
        branches = workers.failure_branches(envs, ctl, setting, rolls, atts, cfg)
    sources = [r for r in rolls if not r.success][:2]
    assert len(sources) == 2 and len(branches) == 2 * cfg.attempts
    t = int(workers.BRANCH_FRACTION * setting.max_episode_steps)
    for src, pair in zip(sources, (branches[:2], branches[2:])):
        for b in pair:  # the failure's own state, status and memory at t; its own noise from there
            assert b.env_seed == src.env_seed and b.start_step == t and b.steps + t <= setting.max_episode_steps
            np.testing.assert_array_equal(b.obs[0], src.obs[t])
            assert b.status[0] == src.status[t] and b.step_memory[0] == src.step_memory[t]
            assert not np.array_equal(b.actions[0], src.actions[t])
        assert pair[0].sampler_seed != pair[1].sampler_seed and not np.array_equal(pair[0].actions, pair[1].actions)
    st = workers.collect_setting(smoke_checkpoint, setting, cfg)
    plain = workers.collect_setting(smoke_checkpoint, setting, cfg.model_copy(update={"branch_failures": 0}))
    assert (st.successes, st.starts) == (plain.successes, plain.starts)  # the same first attempts
    assert len(st.episodes) == len(plain.episodes) + 2 * cfg.attempts
    kept = [r for r in st.rollouts if r.start_step > 0]
    assert st.branched == len(kept) == sum(b.success for b in branches) and all(r.success for r in kept)


@pytest.mark.parametrize("setting_name", ["pick_nominal", "stack_nominal"])
def test_episodes_do_not_depend_on_how_many_envs_run_side_by_side(smoke_checkpoint, setting_name):
    """K = 1 (one env, episodes in turn) and K = 8 (eight envs, one batched policy call per step,
    finished episodes leaving the batch) give the same episodes, bit for bit, on the same seeds."""
    from envs.factory import make_env
    from sentinel.rollout import run_episodes

    setting = load_grid("default")[setting_name]
    policy = workers.deployed_policy(smoke_checkpoint)
    seeds = list(range(8))
    runs = {}
    for k in (1, 8):
        envs = [make_env(setting) for _ in range(k)]
        try:
            ctl = workers.controller(policy, setting, RolloutConfig())  # as the loop integrates
            runs[k] = run_episodes(envs, ctl, setting, seeds, record=True, fresh_scene=True)
        finally:
            for e in envs:
                e.close()
    one, eight = runs[1], runs[8]
    assert [r.env_seed for r in one] == [r.env_seed for r in eight] == seeds
    lengths = {r.steps for r in eight}
    assert len(lengths) > 1, "every episode ran equally long: nothing left the batch early"
    for a, b in zip(one, eight):
        assert (a.success, a.steps, a.thoughts) == (b.success, b.steps, b.thoughts), a.env_seed
        assert np.array_equal(a.actions, b.actions) and np.array_equal(a.obs, b.obs), a.env_seed
        assert np.array_equal(a.status, b.status) and a.step_memory == b.step_memory


def test_sequential_measurement_stops_at_the_first_look_that_decides(smoke_checkpoint):
    from envs.factory import make_env
    from sentinel.config import RolloutConfig
    from sentinel.rollout import run_episodes
    from sentinel.sequential import SequentialRule

    setting = load_grid("smoke")["pick_nominal"].model_copy(update={"episodes": 24})
    rule = SequentialRule(tau_low=0.2, tau_high=0.8, batch=6, max_episodes=24)
    r = workers.measure_setting(smoke_checkpoint, setting, 24,
                                rollout=RolloutConfig(envs_per_worker=6, fresh_scene=True), rule=rule)
    # the same seeds, all 24 episodes: the rule must have stopped at its first deciding look
    envs = [make_env(setting) for _ in range(6)]
    try:
        policy = workers.deployed_policy(smoke_checkpoint)
        full = run_episodes(envs, workers.controller(policy, setting, RolloutConfig()), setting,
                            [setting.seed + i for i in range(24)], fresh_scene=True)
    finally:
        for e in envs:
            e.close()
    stop = next(n for n in (6, 12, 18, 24) if rule.decide(sum(x.success for x in full[:n]), n) is not None)
    assert (r.episodes, r.successes) == (stop, sum(x.success for x in full[:stop]))


def test_the_expert_control_keeps_labelled_successes_with_their_masks(tmp_path):
    from sentinel.checkpoint import load_deployed
    from sentinel.data import build_dataset

    setting = next(s for s in load_grid("default").settings if s.name == "pick_distractor")
    st = workers.collect_expert(setting, CollectConfig(strategy="expert", starts=4, budget=3, hindsight=0,
                                                       **UNLABELLED))
    assert st.strategy == "expert" and 1 <= st.kept <= 3 and st.kept <= st.successes <= 4
    back = workers.load_rollouts(workers.save_rollouts(st.rollouts, tmp_path / "d.npz"))
    for a, b in zip(st.rollouts, back):
        assert b.success and b.self_labelled and np.array_equal(a.action_mask, b.action_mask)
        assert b.step_memory[0].startswith("plan :") and len(b.step_memory) == b.steps == len(b.actions)
    policy = load_deployed("tests/data/smoke_policy")
    data = build_dataset(back, policy.tokenizer, policy.cfg)
    assert len(data) == sum(r.steps for r in back) and float(data.supervised.sum()) == 0  # action loss only


def test_bench_temperature_pairs_every_model_and_temperature_against_the_reference():
    from bench import temperature

    out = temperature.main(["--grid", "smoke", "--settings", "pick_nominal", "--episodes", "2",
                            "--temperatures", "0.5", "--workers", "1"])
    rows = {(r["model"], r["temperature"]): r for r in out["rows"]}
    assert set(rows) == {(temperature.SMOKE_CHECKPOINT, 1.0), (temperature.SMOKE_CHECKPOINT, 0.5)}
    ref = rows[(temperature.SMOKE_CHECKPOINT, 1.0)]
    assert ref["diff"] == 0 and ref["gained"] == ref["lost"] == 0     # the reference against itself
    assert all(0 <= r["sr"] <= 1 and r["ci_low"] <= r["diff"] <= r["ci_high"] for r in rows.values())


def test_a_pooled_env_gives_the_same_episode_for_a_seed_whatever_it_ran_before(smoke_checkpoint, monkeypatch):
    """CPU PhysX keeps solver state across resets (PushCube: seed 100001 took 24 steps on a new env and
    12 after other episodes): a task must rebuild a pooled env's scene before its first episode."""
    from collections import OrderedDict

    monkeypatch.setattr(workers, "_POOLS", OrderedDict())  # fresh envs, whatever earlier tests left in the pool
    push = load_grid("default")["push_nominal"]
    first = workers.measure_setting(smoke_checkpoint, push, 8, seed_offset=100_000)
    workers.measure_setting(smoke_checkpoint, push, 8)  # other episodes on the same pooled envs
    again = workers.measure_setting(smoke_checkpoint, push, 8, seed_offset=100_000)
    assert [(e.seed, e.success, e.steps) for e in again.outcomes] == \
        [(e.seed, e.success, e.steps) for e in first.outcomes]


def test_collection_samples_with_its_own_flow_steps_when_set(smoke_checkpoint, pick):
    """`collect.flow_steps`: collecting at 10 Euler steps under a 2-step deployment is collecting with a
    10-step rollout, action for action; unset, collection runs what the deployed model runs."""
    cfg = CollectConfig(strategy="successes", starts=3, attempts=1, budget=10, hindsight=0)
    two, ten = RolloutConfig(flow_steps=2), RolloutConfig(flow_steps=10)
    assert workers.collect_rollout(cfg, two) is two
    own = workers.collect_setting(smoke_checkpoint, pick, cfg.model_copy(update={"flow_steps": 10}), two)
    same = workers.collect_setting(smoke_checkpoint, pick, cfg, ten)
    assert own.episodes == same.episodes and own.rollouts
    for a, b in zip(own.rollouts, same.rollouts, strict=True):
        np.testing.assert_array_equal(a.actions, b.actions)
    plain = workers.collect_setting(smoke_checkpoint, pick, cfg, two)
    assert any(not np.array_equal(a.actions[:1], b.actions[:1]) for a, b in zip(plain.rollouts, own.rollouts))
