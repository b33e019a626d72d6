"""The measuring schedule (`schedule.rotate`, sentinel/secl/schedule.py): off, every setting every
round; on, a round measures the watched settings and the least recently measured of the rest,
every setting of the rest is measured within ceil(rest / R) rounds, a drop is flagged and watched,
and the round (run_round) measures nothing else."""
from __future__ import annotations

import math
from concurrent.futures import Future

import numpy as np
import pandas as pd
import pytest

from bench import schedule as bench_schedule
from envs.settings import load_grid
from sentinel import forgetting
from sentinel.boundary import Episode, SettingResult
from sentinel.config import loop_config
from sentinel.secl import schedule
from sentinel.secl.executor import Model
from sentinel.secl.round import run_round
from sentinel.workers import CollectStats

GRID = list(load_grid("default").settings)


def cfg(**more):
    return loop_config("default", {"schedule.rotate": 3, **more})


def history(rows: dict[int, dict[str, float]]) -> pd.DataFrame:
    return forgetting.matrix_from_rows(rows)


def test_off_measures_every_setting_every_round():
    h = history({0: {s.name: 1.0 for s in GRID}})
    for k in (1, 2, 7):
        p = schedule.plan(GRID, h, k, loop_config("default"))
        assert p.full and [s.name for s in p.active] == [s.name for s in GRID] and not p.skipped


def test_a_capped_round_measures_the_rotated_then_flagged_new_and_least_recently_measured():
    names = [s.name for s in GRID]
    sr = {n: 1.0 for n in names}
    band = names[:8]
    for n in band:
        sr[n] = 0.5                                  # eight near-band settings: all watched without a cap
    rows = {0: dict(sr), 1: dict(sr), 2: {n: v for n, v in sr.items() if n not in band[:3]}}
    rows[2][names[10]] = 0.7                         # a mastered setting that dropped: flagged
    rows[0].pop(names[11]), rows[1].pop(names[11])   # never measured
    rows[2].pop(names[11])
    p = schedule.plan(GRID, history(rows), 3, cfg(**{"schedule.max_measured": 8}))
    assert len(p.active) == 8 and len(p.rotated) == 3   # the cap holds; the rotation keeps its share
    # 5 watched kept: the flagged, the never measured, then band[:3] (last measured at round 1, the others at 2)
    assert set(p.watched) == {names[10], names[11], *band[:3]}
    uncapped = schedule.plan(GRID, history(rows), 3, cfg())
    assert len(uncapped.watched) == 10 and set(p.watched) < set(uncapped.watched)
    with pytest.raises(ValueError, match=r"schedule.max_measured \(3\) must exceed schedule.rotate \(3\)"):
        cfg(**{"schedule.max_measured": 3})


def test_watched_rotated_and_skipped_settings():
    names = [s.name for s in GRID]
    sr = {n: 1.0 for n in names}
    sr[names[0]], sr[names[1]] = 0.5, 0.85          # in the band; within the margin of it
    sr[names[2]] = 0.0                              # too hard: part of the rest
    rows = {0: dict(sr), 1: dict(sr)}
    rows[1][names[3]] = 0.8                         # a mastered setting that dropped from 1.0 to 0.8: flagged
    rows[1][names[4]] = 0.95                        # within flag_drop of its mean: not flagged (and outside the margin)
    rows[0].pop(names[5])
    rows[1].pop(names[5])                           # never measured: watched
    p = schedule.plan(GRID, history(rows), 2, cfg())
    assert p.flagged == [names[3]]
    assert set(p.watched) == {names[0], names[1], names[3], names[5]}
    assert len(p.rotated) == 3 and not set(p.rotated) & set(p.watched)
    active = [s.name for s in p.active]
    assert active == [n for n in names if n in set(p.watched) | set(p.rotated)]  # grid order
    assert set(active) | set(p.skipped) == set(names) and not set(active) & set(p.skipped) and not p.full
    # every round that is a multiple of full_every measures every setting
    assert schedule.plan(GRID, history(rows), 4, cfg(**{"schedule.full_every": 2})).full


def test_every_setting_of_the_rest_is_measured_within_a_cycle_and_the_cost_is_bounded():
    """Drive the schedule round after round with a grid that keeps growing: each round measures
    at most watched + R settings, and no setting of the rest waits longer than ceil(rest / R)."""
    c = cfg(**{"schedule.rotate": 4})
    grid = list(GRID)
    sr = {s.name: (1.0 if i % 3 else 0.0) for i, s in enumerate(grid)}  # nothing near the band
    rows = {0: dict(sr)}
    last = {n: 0 for n in sr}
    for k in range(1, 25):
        if k % 5 == 0:  # the frontier admits a setting, learnt at once
            new = grid[0].model_copy(update={"name": f"admitted_{k}"})
            grid.append(new)
            sr[new.name] = 1.0
        p = schedule.plan(grid, history(rows), k, c)
        assert len(p.active) <= len(p.watched) + 4
        rows[k] = {s.name: sr[s.name] for s in p.active}
        for s in p.active:
            gap = k - last.get(s.name, k)
            assert gap <= schedule.cycle(len(grid), 4), (s.name, k, gap)
            last[s.name] = k
    assert all(k - v <= schedule.cycle(len(grid), 4) for v in last.values())


def test_the_matrix_metrics_carry_a_skipped_cell_forward():
    m = history({0: {"a": 1.0, "b": 0.5}, 1: {"a": 0.8}, 2: {"b": 0.6}})
    f = forgetting.forgetting(m)
    assert f.loc[1, "a"] == pytest.approx(0.2) and f.loc[2, "a"] == pytest.approx(0.2)  # still forgotten at 2
    assert f.loc[1, "b"] == 0.0
    rm = forgetting.round_metrics(m)
    assert rm.loc[1, "mean_sr"] == pytest.approx((0.8 + 0.5) / 2)  # b's last SR, not a mean over a only
    assert rm.loc[2, "bwt"] == pytest.approx(((0.8 - 1.0) + (0.6 - 0.5)) / 2)
    assert np.isnan(m.loc[1, "b"])  # the matrix itself keeps the cell empty


class Jobs:
    """Every setting succeeds on half its episodes (all inside the band) except the mastered ones;
    collection keeps nothing, so the round ends after selection. Records the measured settings."""

    def __init__(self, mastered: set[str]):
        self.mastered, self.seen = mastered, []

    def submit(self, kind, **args):
        s = args["setting"]
        self.seen.append((kind, s.name))
        f = Future()
        if kind == "collect":
            f.set_result(CollectStats(setting=s.name, strategy="successes", starts=1, attempts=1, successes=0,
                                      kept=0, varying_start_fraction=None, always_success_starts=0,
                                      never_success_starts=1, seconds=0.0))
            return f
        n, first = args["episodes"], args["seed_offset"]
        wins = n if s.name in self.mastered else n // 2
        f.set_result(SettingResult(setting=s.name, successes=wins, episodes=n,
                                   outcomes=[Episode(seed=first + i, success=i < wins, steps=5) for i in range(n)]))
        return f


def test_a_round_measures_and_selects_only_the_planned_settings(tmp_path):
    names = [s.name for s in GRID]
    band = set(names[:4])
    h = history({0: {n: (0.5 if n in band else 1.0) for n in names}})
    jobs = Jobs(mastered=set(names) - band)
    c = cfg(**{"selection.rule": "fixed"})
    out = run_round(c, GRID, Model("ck", "d"), 1, tmp_path, jobs, history=h)
    planned = {s.name for s in out.plan.active}
    assert planned == band | set(out.plan.rotated) and len(out.plan.rotated) == 3
    assert {n for k, n in jobs.seen if k == "measure"} == planned
    assert set(out.boundary) == band and out.status == "no-successes"
    assert [s.name for s in out.settings] == names  # the round's grid is still all of it


def test_a_fifteen_point_drop_is_flagged_within_two_cycles():
    """The schedule's forgetting-detection power, simulated (bench.schedule, independent episodes:
    conservative): on a 40-setting grid with R = 6 (a cycle of 6 rounds), a mastered setting that
    drops 15 points is flagged within a cycle and one round (the drop may come just after its
    turn) at least 80% of the time, and false flags stay rare."""
    c = loop_config("frontier", {"schedule.rotate": 6})
    out = bench_schedule.simulate(c, size=40, mastered=0.95, drop=0.15, episodes=30, trials=120, rounds=14, seed=3)
    assert out["cycle"] == 6, out
    assert out["detect_within"][out["cycle"]] >= 0.8, out
    assert out["false_flags_per_round"] <= 0.5, out
    assert out["measured_max"] <= math.ceil(0.6 * 40), out


def test_a_setting_whose_training_stalled_is_parked_for_as_many_rounds(tmp_path):
    """`frontier.stall_rounds` K = 2: trained in two promoted rounds in a row with SR up less than
    `stall_gain`: parked for the next two rounds, then back; one that learns is never parked."""
    from sentinel.secl import select

    c = loop_config("default", {"frontier.stall_rounds": 2, "frontier.stall_gain": 0.05})
    rows = {0: {"stuck": 0.30, "learns": 0.30, "new": None}, 1: {"stuck": 0.32, "learns": 0.40},
            2: {"stuck": 0.33, "learns": 0.55}}
    m = history({k: {n: v for n, v in r.items() if v is not None} for k, r in rows.items()})
    trained = {1: ["stuck", "learns"], 2: ["stuck", "learns"]}
    assert select.parked(m, trained, c) == ["stuck"]
    m3 = forgetting.with_row(m, 3, {"stuck": 0.33, "learns": 0.6})  # round 3 left it out: parked one more round
    assert select.parked(m3, {**trained, 3: ["learns"]}, c) == ["stuck"]
    m4 = forgetting.with_row(m3, 4, {"learns": 0.7})                  # its parking is over (a skipped cell, too)
    assert select.parked(m4, {**trained, 3: ["learns"], 4: ["learns"]}, c) == []
    assert select.parked(m, {1: ["stuck"], 2: []}, c) == []          # no streak of two
    assert select.parked(m, trained, loop_config("default")) == []    # off by default
    # run_round leaves it out of the boundary
    names = [s.name for s in GRID]
    band = names[:3]
    h = history({0: {n: (0.5 if n in band else 1.0) for n in names}, 1: {n: (0.5 if n in band else 1.0) for n in names},
                 2: {n: (0.5 if n in band else 1.0) for n in names}})
    out = run_round(loop_config("default", {"frontier.stall_rounds": 2, "selection.rule": "fixed"}), GRID,
                    Model("ck", "d"), 3, tmp_path, Jobs(mastered=set(names) - set(band)), history=h,
                    boundaries={1: band, 2: band[:2]})
    assert out.boundary == [band[2]]


def test_a_capped_boundary_keeps_what_is_collecting_then_the_never_and_least_recently_trained():
    from sentinel.secl import select

    boundary = ["a", "b", "c", "d", "e"]
    trained = {1: ["a", "b"], 2: ["b", "c"], 3: ["a"]}            # last trained: a 3, b 2, c 2; d, e never
    assert select.capped(boundary, trained, 3) == ["b", "d", "e"]  # d, e never; then b (2, before c in order)
    assert select.capped(boundary, trained, 3, keep=["a"]) == ["a", "d", "e"]
    assert select.capped(boundary, trained, 0) == boundary and select.capped(boundary, trained, 5) == boundary
    with pytest.raises(ValueError, match=r"selection.max_boundary \(4\) must be at least frontier.min_settings \(9\)"):
        loop_config("frontier", {"selection.max_boundary": 4})
