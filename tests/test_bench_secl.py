"""The ablation's final evaluation is cached per model, so resuming an ablation never
re-simulates a model it has judged; the A/A arm's second run of W_base is never served from the
first. Bad arms, rounds and frontier inputs are refused before any compute."""
from __future__ import annotations

from concurrent.futures import Future

from envs.settings import load_grid
from flows import ablation
from sentinel.config import RolloutConfig, loop_config
from sentinel.secl.measure import grid_settings, measure_budget

CKPT = "tests/data/smoke_policy"


class CountingPool:
    """An executor that counts its measure jobs (`sentinel.secl.executor.Executor`)."""

    def __init__(self):
        self.calls = []

    def submit(self, kind, model, setting, episodes, **rest):
        self.calls.append((setting.name, episodes))
        f = Future()
        f.set_result(("measured", setting.name, episodes, len(self.calls)))
        return f


def test_final_evaluation_is_cached_per_model_budget_and_repeat(tmp_path):
    settings = grid_settings(load_grid("smoke"), None)
    budget = {s.name: 4 for s in settings}
    pool = CountingPool()
    first = measure_budget(pool, CKPT, settings, budget, RolloutConfig(), cache=tmp_path)
    assert len(pool.calls) == len(settings)
    assert measure_budget(pool, CKPT, settings, budget, RolloutConfig(), cache=tmp_path) == first
    assert len(pool.calls) == len(settings)                      # served from work/final/
    again = measure_budget(pool, CKPT, settings, budget, RolloutConfig(), cache=tmp_path, repeat=1)
    assert len(pool.calls) == 2 * len(settings) and again != first  # the A/A run simulates again
    more = dict(budget, **{settings[0].name: 8})
    measure_budget(pool, CKPT, settings, more, RolloutConfig(), cache=tmp_path)
    assert len(pool.calls) == 3 * len(settings)                  # another budget is another evaluation


def test_frontier_refuses_bad_input_before_any_compute(tmp_path, capsys):
    import pytest

    from bench import frontier

    (tmp_path / "online").mkdir()
    cases = [(["--online", str(tmp_path / "online"), "--boundary", "pick_nominal"], "adapter_config.json"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--alphas", "0.5,x"], "--alphas"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--alphas", "1.5"], "[1.5]"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--alphas", "0.5/x"], "--alphas"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--alphas", "0.5/1.5"], "[1.5]"),
             (["--online", CKPT, "--boundary", "pick_nominal", "--settings", "pick_nowhere"], "pick_nowhere"),
             (["--online", CKPT, "--boundary", "pick_nominal,pick_nowhere"], "pick_nowhere")]
    (tmp_path / "fake").mkdir()
    (tmp_path / "fake" / "adapter_config.json").write_text("{}")
    for argv, needle in cases:
        argv = [a if a != CKPT else str(tmp_path / "fake") for a in argv]
        with pytest.raises(SystemExit):
            frontier.main(argv + ["--cache", str(tmp_path / "w")])
        assert needle in capsys.readouterr().err
    assert not (tmp_path / "w").exists()  # nothing measured, nothing written


def test_frontier_reads_an_alpha_or_an_action_and_reasoner_pair():
    from bench.frontier import parse_alpha

    assert parse_alpha("0.5") == (0.5, None) and parse_alpha("0.5/0") == (0.5, 0.0)


def test_ablation_refuses_bad_arms_and_rounds_before_any_compute():
    import pytest

    for arms, rounds, needle in [(["default", "lora"], 3, "unknown ['lora']"), ([], 3, "empty"),
                                 (["default", "default"], 3, "twice"), (["default"], 0, "rounds must be >= 1, got 0")]:
        with pytest.raises(ValueError, match=needle.replace("[", r"\[").replace("]", r"\]")):
            ablation.check_arms(arms, rounds)
    ablation.check_arms(list(ablation.DEFAULT_ARMS), 3)
    cfg = ablation.arm_config("plain_lora", "default", loop_config("default").tracking, 3)
    assert (cfg.secl.beta == 0 and cfg.variant == "plain_lora" and cfg.tracking.base_model == "secl-policy"
            and cfg.tracking.model_name == "secl-policy-plain_lora")


def test_a_replicate_is_its_own_lineage_with_its_own_seeds_and_bad_replicates_or_blocks_are_refused():
    import pytest

    base = loop_config("default").tracking
    r0 = ablation.arm_config("default", "default", base, 3)
    r2 = ablation.arm_config("default", "default", base, 3, replicate=2)
    assert (r0.replicate, r0.variant, r0.tracking.model_name) == (0, "default", "secl-policy-default")
    assert (r2.replicate, r2.variant, r2.tracking.model_name) == (2, "default-r2", "secl-policy-default-r2")
    assert r2.tracking.base_model == "secl-policy" and r2.train.seed == r0.train.seed  # the seed moves in envs.seeds
    for kw, needle in [({"replicates": 0}, "replicates must be in"), ({"replicates": 99}, "replicates must be in"),
                       ({"final": "collection"}, "final must be one of dev, confirm, test")]:
        with pytest.raises(ValueError, match=needle):
            ablation.check_arms(["default"], 3, **kw)


def test_the_final_evaluation_cache_tells_the_dev_block_from_the_test_block(tmp_path):
    from envs import seeds

    settings = grid_settings(load_grid("smoke"), None)
    budget = {s.name: 4 for s in settings}
    pool = CountingPool()
    dev = measure_budget(pool, CKPT, settings, budget, RolloutConfig(), cache=tmp_path)
    test = measure_budget(pool, CKPT, settings, budget, RolloutConfig(), seed_offset=seeds.TEST.start,
                          cache=tmp_path)
    assert len(pool.calls) == 2 * len(settings) and test != dev


class TemperaturePool:
    """An executor whose W_base succeeds more often the lower the temperature (SR = 1 - T / 2 in
    every setting) and whose reference model succeeds at 0.7; it records each job's seed offset."""

    def __init__(self):
        self.jobs = []

    def submit(self, kind, model, setting, episodes, seed_offset=0, temperature=1.0, **rest):
        from sentinel.boundary import Episode, SettingResult

        self.jobs.append((model.checkpoint, setting.name, seed_offset, temperature))
        rate = 0.7 if model.checkpoint == "ref" else 1 - temperature / 2
        wins = round(rate * episodes)
        f = Future()
        f.set_result(SettingResult(setting=setting.name, successes=wins, episodes=episodes,
                                   outcomes=[Episode(seed=i, success=i < wins, steps=1) for i in range(episodes)]))
        return f


def test_the_sharpening_control_picks_its_temperature_on_dev_boundary_seeds_only():
    settings = grid_settings(load_grid("smoke"), None)
    boundary = [settings[0].name, settings[1].name]
    pool = TemperaturePool()
    out = ablation.match_temperature(pool, "w_base", "ref", settings, boundary, {s.name: 20 for s in settings},
                                     RolloutConfig())
    assert out["temperature"] == 0.5 and out["reference_sr"] == 0.7        # 1 - 0.5 / 2 = 0.75, closest to 0.7
    assert {s for _, s, _, _ in pool.jobs} == set(boundary)                # the boundary only
    assert {off for *_, off, _ in pool.jobs} == {0}                        # dev seeds, never the test block
    import pytest

    with pytest.raises(ValueError, match="'sharpen' matches a learning arm"):
        ablation.check_arms(["sharpen", "none"], 3)


def test_an_evaluation_of_some_settings_is_never_served_as_one_of_all(tmp_path):
    """The sharpening control evaluates W_base on the boundary only, then on every setting at the
    same temperature and seeds: the two are different cache entries."""
    settings = grid_settings(load_grid("smoke"), None)
    budget = {s.name: 4 for s in settings}
    pool = CountingPool()
    some = measure_budget(pool, CKPT, settings[:1], budget, RolloutConfig(), cache=tmp_path, temperature=0.5)
    every = measure_budget(pool, CKPT, settings, budget, RolloutConfig(), cache=tmp_path, temperature=0.5)
    assert len(some) == 1 and len(every) == len(settings) and len(pool.calls) == 1 + len(settings)
