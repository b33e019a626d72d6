"""The round as a plain function (`sentinel.secl.round.run_round`) and its executors: submissions
longest first whatever the executor, the same results in-process and in a process pool, and a
core that imports neither Prefect nor MLflow."""
from __future__ import annotations

import subprocess
import sys
from concurrent.futures import Future, ProcessPoolExecutor
from multiprocessing import get_context

import pytest

from envs import seeds
from envs.settings import load_grid
from sentinel.boundary import Episode, SettingResult
from sentinel.config import RolloutConfig, loop_config
from sentinel.secl import collect, measure, videos
from sentinel.secl.executor import InProcess, Model, Pool, submit_all
from sentinel.secl.log import NullLog
from sentinel.secl.round import run_round
from sentinel.workers import CollectStats

CKPT = "tests/data/smoke_policy"


def settings_by_length():
    """Three settings of the default grid, each with a different most env steps (episodes x step limit)."""
    grid = {s.name: s for s in load_grid("default").settings}
    return [grid["pick_nominal"], grid["stack_nominal"], grid["push_nominal"].model_copy(update={"episodes": 40})]


class Recorder:
    """An executor that records what it is given, in order, and answers at once."""

    def __init__(self, answer=None):
        self.submitted: list[tuple[str, str, int]] = []
        self.answer = answer or (lambda kind, args: (kind, args["setting"].name))

    def submit(self, kind, **args):
        self.submitted.append((kind, args["setting"].name, args.get("episodes", args["setting"].episodes)))
        f = Future()
        f.set_result(self.answer(kind, args))
        return f


def test_every_stage_submits_longest_first_and_returns_in_job_order():
    ss = settings_by_length()
    steps = {s.name: s.max_episode_steps * s.episodes for s in ss}
    assert len(set(steps.values())) == 3, steps
    longest = sorted(steps, key=lambda n: -steps[n])
    model = Model("ck", "d")
    ex = Recorder()
    out = [f.result() for f in measure.submit(ex, model, [(s, 0) for s in ss])]
    assert [n for _, n, _ in ex.submitted] == longest and [n for _, n in out] == [s.name for s in ss]
    cfg = loop_config("default")
    for stage in (lambda e: collect.submit(e, model, ss, cfg, 1, 0, NullLog()),
                  lambda e: videos.submit(e, model, model, ss, cfg.rollout, NullLog())):
        ex = Recorder()
        out = [f.result() for f in stage(ex)]
        assert [n for _, n, _ in ex.submitted] == longest and [n for _, n in out] == [s.name for s in ss]
    # a job's own episode count is what counts: a short setting with many episodes goes first
    ex = Recorder()
    jobs = [dict(setting=ss[1], episodes=1), dict(setting=ss[0], episodes=1000)]
    assert [f.result()[1] for f in submit_all(ex, "measure", jobs)] == [ss[1].name, ss[0].name]
    assert [n for _, n, _ in ex.submitted] == [ss[0].name, ss[1].name]


def fake_result(name: str, successes: int, n: int, first: int = 0) -> SettingResult:
    eps = [Episode(seed=first + i, success=i < successes, steps=5) for i in range(n)]
    return SettingResult(setting=name, successes=successes, episodes=n, outcomes=eps)


def fake_jobs(kind, args):
    """Every setting succeeds on half its episodes; collection keeps nothing."""
    s = args["setting"]
    if kind == "collect":
        return CollectStats(setting=s.name, strategy="successes", starts=1, attempts=1, successes=0, kept=0,
                            varying_start_fraction=None, always_success_starts=0, never_success_starts=1, seconds=0.0)
    n = args["episodes"]
    return fake_result(s.name, n // 2, n, args["seed_offset"])


def test_a_round_that_collects_nothing_ends_before_training(tmp_path):
    cfg = loop_config("smoke")
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    ex = Recorder(fake_jobs)
    out = run_round(cfg, ss, Model("ck", "d"), 1, tmp_path, ex)
    assert out.status == "no-successes" and out.dataset.episodes == 0 and out.boundary == [s.name for s in ss]
    assert list(out.seconds) == ["measure", "select_boundary", "collect"]
    kinds = [k for k, _, _ in ex.submitted]
    assert kinds == ["measure"] * 3 + ["measure"] * 3 + ["collect"] * 3 + ["measure"] * 3  # + the boundary's top-up
    assert all(r.episodes == cfg.verdict.boundary_episodes for r in out.before)  # topped up to the verdict's count


def test_a_pooled_boundary_budget_spreads_the_verdicts_episodes_over_the_boundary(tmp_path):
    """`verdict.boundary_pairs`: the boundary's pooled episodes stay put as it grows: each setting
    gets the pooled count over the boundary's size, at most `boundary_episodes`, at least the grid's."""
    assert measure.boundary_budget(60, 0, 9) == 60                 # off: boundary_episodes each
    assert measure.boundary_budget(60, 360, 6) == 60 and measure.boundary_budget(60, 360, 9) == 40
    assert measure.boundary_budget(60, 360, 4) == 60 and measure.boundary_budget(60, 100, 3) == 34  # capped; rounded up
    cfg = loop_config("smoke", {"verdict.boundary_episodes": 8, "verdict.boundary_pairs": 21})
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    out = run_round(cfg, ss, Model("ck", "d"), 1, tmp_path, Recorder(fake_jobs))
    assert len(out.boundary) == 3 and all(r.episodes == 7 for r in out.before)  # ceil(21 / 3): grid's 6 < 7 < 8


class Lazy(Future):
    """A future that notes in `events` when its result is taken."""

    def __init__(self, events, name, value):
        super().__init__()
        self.events, self.name = events, name
        self.set_result(value)

    def result(self, timeout=None):
        self.events.append(("result", self.name))
        return super().result(timeout)


def test_collection_starts_in_a_boundary_setting_once_its_own_test_has_decided(tmp_path):
    """The selection's results are taken longest first; a setting decided "inside" has its collection
    job submitted before the next setting's result is taken, and the dataset keeps grid order."""
    cfg = loop_config("smoke")
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    events = []

    class Ex(Recorder):
        def submit(self, kind, **args):
            events.append(("submit", kind, args["setting"].name))
            return Lazy(events, args["setting"].name, fake_jobs(kind, args))

    out = run_round(cfg, ss, Model("ck", "d"), 1, tmp_path, Ex())
    assert out.boundary == [s.name for s in ss]
    sel_from = [i for i, e in enumerate(events) if e[0] == "submit" and e[1] == "measure"][len(ss)]  # selection's first
    taken = [e[1] for e in events[sel_from:] if e[0] == "result"][: len(ss)]
    collects = [i for i, e in enumerate(events) if e[:2] == ("submit", "collect")]
    assert len(collects) == len(ss)
    last_taken = max(i for i, e in enumerate(events) if e == ("result", taken[-1]) and i > sel_from)
    assert collects[0] < last_taken  # the first setting collects while the last test's result is still to come
    assert [events[i][2] for i in collects] == taken  # each as soon as its own test decided


def test_an_empty_boundary_ends_the_round_after_selection(tmp_path):
    cfg = loop_config("smoke", {"secl.tau_low": 0.9, "secl.tau_high": 0.95, "selection.rule": "fixed"})
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    ex = Recorder(fake_jobs)
    out = run_round(cfg, ss, Model("ck", "d"), 1, tmp_path, ex, NullLog())
    assert out.status == "empty-boundary" and "nothing to learn" in out.reason and out.boundary == []
    assert [k for k, _, _ in ex.submitted] == ["measure"] * 3 and list(out.seconds) == ["measure", "select_boundary"]


def test_the_core_imports_neither_prefect_nor_mlflow():
    code = ("import sys; import sentinel.secl.round, sentinel.secl.executor, sentinel.secl.measure; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & {'prefect', 'mlflow', 'flows', 'bench'}))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout + out.stderr


@pytest.mark.sim
def test_in_process_and_process_pool_executors_give_identical_results():
    """The same jobs (fixed-budget, sequential and top-up measures, one collection) on the smoke
    grid: the same SettingResults, episode by episode, in-process and in a spawned pool."""
    cfg = loop_config("smoke")
    ss = measure.grid_settings(load_grid("smoke"), 2)
    model, rollout = Model(CKPT), RolloutConfig()
    rule = {"tau_low": 0.2, "tau_high": 0.8, "delta": 0.15, "alpha": 0.05}
    jobs = [(s, 0) for s in ss] + [(ss[0].model_copy(update={"episodes": 2}), 2)]

    def run(ex):
        fixed = [f.result() for f in measure.submit(ex, model, jobs, rollout)]
        sel = (ss[1].model_copy(update={"episodes": 4}), seeds.selection_offset(0, 1))
        seq = [f.result() for f in measure.submit(ex, model, [sel], rollout, rule)]
        (stats,) = [f.result() for f in collect.submit(ex, model, ss[:1], cfg.model_copy(update={
            "collect": cfg.collect.model_copy(update={"starts": 2, "attempts": 1})}), 1, 0, NullLog())]
        return ([r.model_dump(exclude={"seconds"}) for r in fixed + seq],
                [(r.env_seed, r.sampler_seed, r.success, r.steps) for r in stats.rollouts], stats.successes)

    here = run(InProcess())
    with ProcessPoolExecutor(2, mp_context=get_context("spawn")) as pool:
        there = run(Pool(pool))
    assert here == there
    assert [r["episodes"] for r in here[0]][:4] == [2, 2, 2, 2] and here[0][3]["outcomes"][0]["seed"] == 2


def test_the_gates_extension_runs_the_next_seeds_for_both_models_and_merges_them():
    """`measure.extend_pairs` (the gate's next look): the named settings get `episodes` more, on
    the seeds right after the ones both models have, for each model; the others are left alone."""
    def answer(kind, args):
        s, off, n = args["setting"], args["seed_offset"], args["episodes"]
        eps = [Episode(seed=s.seed + off + i, success=bool(i % 2), steps=3) for i in range(n)]
        return SettingResult(setting=s.name, successes=sum(e.success for e in eps), episodes=n, outcomes=eps)

    grid = {s.name: s.model_copy(update={"episodes": 4}) for s in load_grid("default").settings}
    settings = [grid["pick_nominal"], grid["push_nominal"]]
    first = [answer("measure", {"setting": s, "seed_offset": 0, "episodes": 4}) for s in settings]
    ex = Recorder(answer)
    before, after = measure.extend_pairs(ex, [Model("deployed"), Model("candidate")], [first, list(first)], settings,
                                         ["pick_nominal"], 3, 60)
    assert ex.submitted == [("measure", "pick_nominal", 3)] * 2
    pick = grid["pick_nominal"].seed
    for res in (before, after):
        by = {r.setting: r for r in res}
        assert [e.seed for e in by["pick_nominal"].outcomes] == [pick + i for i in range(7)]
        assert by["push_nominal"].episodes == 4
    with pytest.raises(ValueError, match="other episode counts"):
        measure.extend_pairs(ex, [Model("deployed"), Model("candidate")], [before, first], settings,
                             ["pick_nominal"], 3, 60)


def test_a_capped_boundary_collects_only_in_the_settings_it_keeps(tmp_path):
    """`selection.max_boundary`: the never trained first, then the least recently trained; collection
    is submitted (early or after selection) in the kept settings only, and the dataset is theirs."""
    cfg = loop_config("smoke", {"selection.max_boundary": 2})
    ss = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    assert len(ss) == 3
    events = []

    class Ex(Recorder):
        def submit(self, kind, **args):
            events.append(("submit", kind, args["setting"].name))
            return Lazy(events, args["setting"].name, fake_jobs(kind, args))

    trained = {1: [ss[0].name, ss[1].name], 2: [ss[1].name]}  # ss[0] last trained at round 1, ss[1] at 2
    keep = [ss[2].name, ss[0].name]  # never trained, then the least recently trained; ss[1] waits
    out = run_round(cfg, ss, Model("ck", "d"), 3, tmp_path, Ex(), boundaries=trained)
    assert out.boundary == [n for n in (s.name for s in ss) if n in keep]
    assert sorted(e[2] for e in events if e[:2] == ("submit", "collect")) == sorted(keep)
