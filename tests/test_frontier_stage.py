"""The frontier stage in the round (sentinel/secl/frontier.py, run_round), on a fake executor: a
boundary run dry grows the grid from the mastered settings, screening reads only the frontier
seed namespace, a proposal the simulator rejects is skipped with its reason, and the admitted
settings are measured, collected and judged like the grid's."""
from __future__ import annotations

from concurrent.futures import Future

import pytest

from envs import seeds
from envs.settings import load_grid
from sentinel.boundary import Episode, SettingResult
from sentinel.config import loop_config
from sentinel.secl import frontier, measure
from sentinel.secl.executor import Model
from sentinel.secl.round import run_round
from sentinel.sequential import decide
from sentinel.workers import CollectStats

CKPT = "tests/data/smoke_policy"


class Jobs:
    """Grid settings succeed every time (mastered), proposed children half the time but the first
    one never; collection keeps nothing (the round ends there). Records (kind, setting, seed offset)."""

    def __init__(self):
        self.seen: list[tuple[str, str, int]] = []
        self.failed = ""

    def submit(self, kind, **args):
        s = args["setting"]
        self.seen.append((kind, s.name, args.get("seed_offset", -1)))
        f = Future()
        if kind == "collect":
            f.set_result(CollectStats(setting=s.name, strategy="successes", starts=1, attempts=1, successes=0, kept=0,
                                      varying_start_fraction=None, always_success_starts=0, never_success_starts=1,
                                      seconds=0.0))
            return f
        n, first = args["episodes"], args["seed_offset"]
        wins = n // 2 if "__" in s.name else n
        if "__" in s.name and not self.failed:  # the first child screened fails every episode: below the band
            self.failed, wins = s.name, 0
        f.set_result(SettingResult(setting=s.name, successes=wins, episodes=n,
                                   outcomes=[Episode(seed=first + i, success=i < wins, steps=5) for i in range(n)]))
        return f


def _cfg(**more):
    return loop_config("smoke", {"secl.tau_low": 0.2, "secl.tau_high": 0.8, "selection.rule": "fixed",
                                 "frontier.min_settings": 2, "frontier.proposals": 4, **more})


def test_a_dry_boundary_grows_the_grid_from_its_mastered_settings(tmp_path, monkeypatch):
    rejected = []

    def check(s):  # the simulator "rejects" the first proposal
        if not rejected:
            rejected.append(s.name)
            return "RuntimeError: no scene"
        return None

    monkeypatch.setattr(frontier, "buildable", check)
    cfg = _cfg()
    grid = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    jobs = Jobs()
    out = run_round(cfg, grid, Model("ck", "d"), 1, tmp_path, jobs)
    g = out.growth
    assert g is not None and [n for n, _ in g.skipped] == rejected and "simulator rejects" in g.skipped[0][1]
    assert len(g.screened) == cfg.frontier.proposals - 1 and len(g.admitted) == len(g.screened) - 1
    assert jobs.failed in {r.setting for r in g.screened} - {s.name for s in g.admitted}  # SR 0: not admitted
    assert [a.name for a in g.admissions] == [s.name for s in g.admitted]
    for a in g.admissions:
        assert a.parent in {s.name for s in grid} and a.direction == "harder" and a.round == 1
    names = [s.name for s in out.settings]
    assert names == [s.name for s in grid] + [s.name for s in g.admitted]
    assert out.boundary == [s.name for s in g.admitted]  # the grid's own settings are mastered
    assert out.status == "no-successes" and "frontier" in out.seconds
    screen = [(n, o) for k, n, o in jobs.seen if k == "measure" and n in {r.setting for r in g.screened}]
    # screened from the frontier namespace's start; the admitted then measured on dev (and topped up there)
    assert {seeds.namespace_of(o) for _, o in screen} == {"frontier", "dev"}
    assert {o for _, o in screen if seeds.namespace_of(o) == "frontier"} == {seeds.FRONTIER.start}
    assert [o for n, o in screen if n == jobs.failed] == [seeds.FRONTIER.start]  # screened only, never on dev
    assert sum(o == seeds.FRONTIER.start for _, o in screen) == len(g.screened)
    assert {n for k, n, _ in jobs.seen if k == "collect"} == set(out.boundary)
    assert {r.setting for r in out.before} == set(names)


def test_the_frontier_stays_out_of_a_round_whose_boundary_is_big_enough(tmp_path, monkeypatch):
    monkeypatch.setattr(frontier, "buildable", lambda s: None)
    cfg = _cfg(**{"frontier.min_settings": 0})
    grid = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    out = run_round(cfg, grid, Model("ck", "d"), 1, tmp_path, Jobs())
    assert out.growth is None and out.status == "empty-boundary" and out.settings == grid


@pytest.mark.sim
def test_screening_runs_the_proposals_in_the_simulator_on_frontier_seeds_only(monkeypatch):
    """The real thing on the smoke policy: the simulator check builds each proposal, the sequential
    test screens it on real episodes from the frontier namespace, and a proposal whose env cannot be
    built (a cube too large for the task) is skipped with the simulator's reason, not an error."""
    from envs import frontier as edits
    from sentinel.secl.executor import InProcess

    cfg = _cfg(**{"frontier.proposals": 2})
    grid = measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes)
    broken = grid[0].model_copy(update={"name": "pick_nominal__broken", "env_kwargs": {"cube_half_size": -1.0}})
    real = edits.edit(grid[0], "spawn", "easier")
    monkeypatch.setattr(edits, "propose", lambda *a, **k: [(broken, real[1]), real])
    ex = InProcess()
    before = [SettingResult(setting=s.name, successes=s.episodes, episodes=s.episodes) for s in grid]
    g = frontier.grow(ex, Model(CKPT, "smoke"), before, grid, cfg, 1, 600)
    assert [n for n, _ in g.skipped] == ["pick_nominal__broken"] and "cube_half_size" in g.skipped[0][1]
    assert [r.setting for r in g.screened] == [real[0].name] and 4 <= g.screened[0].episodes <= real[0].episodes
    assert {seeds.namespace_of(e.seed - real[0].seed) for e in g.screened[0].outcomes} == {"frontier"}
    assert [k for k, _ in ex.submitted] == ["measure"]
    r = g.screened[0]
    said = decide(r.successes, r.episodes, cfg.secl.tau_low, cfg.secl.tau_high, delta=cfg.selection.delta,
                  alpha=cfg.selection.alpha, max_episodes=real[0].episodes)
    assert said is not None and ([s.name for s in g.admitted] == [real[0].name]) == (said == "inside")


class HeldLog:
    """A logger that keeps the held-out measurements and ignores the rest."""

    def __init__(self):
        self.held: list[tuple[int, list[str]]] = []

    def held_out(self, step, results):
        self.held.append((step, [r.setting for r in results]))

    def __getattr__(self, name):
        return lambda *a, **k: None


def test_held_out_settings_are_measured_at_round_one_and_never_proposed(tmp_path, monkeypatch):
    monkeypatch.setattr(frontier, "buildable", lambda s: None)
    cfg = _cfg(**{"frontier.held_out": 3, "frontier.proposals": 64})
    held = frontier.held_out_settings(cfg)
    assert len(held) == 3 and held == frontier.held_out_settings(cfg)  # the same every round
    log, jobs = HeldLog(), Jobs()
    out = run_round(cfg, measure.grid_settings(load_grid(cfg.grid), cfg.eval_episodes), Model("ck", "d"), 1,
                    tmp_path, jobs, log)
    assert log.held == [(0, [s.name for s in held])]  # round 1 measures the deployed model: round 0
    assert all(o == 0 for k, n, o in jobs.seen if n in {s.name for s in held})  # on the evaluation seeds
    assert not {s.name for s in held} & {r.setting for r in out.growth.screened}
    log2 = HeldLog()
    run_round(cfg, out.settings, Model("ck", "d"), 2, tmp_path, Jobs(), log2)
    assert log2.held == []  # measured again only after a promoted round (every `held_out_every`)
