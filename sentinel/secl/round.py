"""One SECL round, as a plain function: the algorithm in order.

    [schedule] -> measure -> select (+ collection in each setting its test has put in the boundary, beside
            the tests still running) -> [frontier] -> collect (the rest, + the boundary's extra "before"
            episodes beside it) -> [replay] -> train -> [evaluate_online] -> fuse -> evaluate (+ the videos beside it)
            -> verdict

`deployed` is the model the round starts from (the flow deploys it from the registry; a benchmark
names a checkpoint). Fan-out jobs go to `executor` (sentinel/secl/executor.py), results to `log`
(sentinel/secl/log.py); this module imports neither Prefect nor MLflow. The flow (flows/secl.py)
wraps it with the registry, the round's MLflow run and the Prefect executor; `bench.round` calls it
on a plain Dask client with the no-op logger. Registration and the alias move are the flow's.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd

from envs.settings import Setting
from sentinel.boundary import SettingResult
from sentinel.config import LoopConfig
from sentinel.secl import adapt, collect, gate, measure, rehearse, replay, schedule, select, videos
from sentinel.secl import frontier as frontier_
from sentinel.secl.adapt import Candidate
from sentinel.secl.collect import Dataset
from sentinel.secl.executor import Executor, Model, gather
from sentinel.secl.gate import Judgement
from sentinel.secl.log import Clock, NullLog, RoundLog


@dataclass
class RoundResult:
    status: str                 # "judged" (the flow registers it), "empty-boundary", "no-successes"
    reason: str
    seconds: dict[str, float]   # wall time per stage
    before: list[SettingResult] = field(default_factory=list)
    boundary: list[str] = field(default_factory=list)
    dataset: Dataset | None = None
    candidate: Candidate | None = None
    after: list[SettingResult] | None = None
    online: list[SettingResult] | None = None
    judgement: Judgement | None = None
    settings: list[Setting] = field(default_factory=list)  # the round's settings: the grid's and any admitted
    growth: frontier_.Growth | None = None                  # the frontier stage's, when it ran
    plan: schedule.Plan | None = None                       # the settings it measured (`schedule.rotate`)


def run_round(cfg: LoopConfig, settings: list[Setting], deployed: Model, round_: int, work: Path,
              executor: Executor, log: RoundLog | None = None, attempt: int = 0,
              before: list[SettingResult] | None = None, clock: Clock | None = None,
              history: pd.DataFrame | None = None, boundaries: dict[int, list[str]] | None = None,
              held_out_base: bool | None = None, replay_from: list[str] | None = None) -> RoundResult:
    """Round `round_` (attempt `attempt` after rejected candidates) from `deployed`; its dataset,
    adapters and candidate go under `work`. `before`: the deployed model's measure, already run
    (a benchmark's steady state); None: measure it. `clock`: where the stages' seconds go (default:
    a new one on `log`). With `frontier.min_settings` above the boundary's size, the frontier stage
    adds settings (`RoundResult.settings`: the grid's and the admitted ones). `history`: the lineage's
    matrix up to `deployed`; with `schedule.rotate` > 0 the round measures only the settings
    `schedule.plan` picks from it (`RoundResult.plan`), the others keep their last cells; with
    `frontier.stall_rounds`, `boundaries` (the lineage's boundary per promoted round) parks the
    settings whose training stalled (`select.parked`). `held_out_base`: whether the held-out
    settings' baseline (the deployed model, at step `round_ - 1`) is still to be measured (None: at
    round 1 only; the flow asks the lineage, so a lineage that turns them on later gets one too).
    `replay_from`: the lineage's earlier fresh collections, newest first; with `collect.replay` the
    round trains on its own and up to that many of theirs per setting it did not collect in."""
    log = log or NullLog()
    clock = clock or Clock(log)
    timeout_s, rollout = cfg.timeouts.task_s, cfg.rollout

    growth, grid = None, list(settings)
    plan = schedule.plan(grid, history, round_, cfg)
    settings = plan.active  # what this round measures; `grid` is every setting, admitted ones included
    log.scheduled(plan)

    def end(status: str, reason: str, **parts) -> RoundResult:
        return RoundResult(status, reason, clock.seconds, settings=grid, growth=growth, plan=plan, **parts)

    with clock("measure"):
        if before is None:
            before = measure.measure(executor, deployed, settings, timeout_s, rollout)
        else:
            planned = {s.name for s in settings}
            before = [r for r in before if r.setting in planned]
        log.measured(before)
    held = frontier_.held_out_settings(cfg)
    if held and (round_ == 1 if held_out_base is None else held_out_base):  # their baseline: the deployed model
        with clock("held_out"):
            log.held_out(round_ - 1, measure.measure(executor, deployed, held, timeout_s, rollout))
    early: dict[str, object] = {}  # boundary setting -> its collection job, submitted once its test said "inside"

    cap = cfg.selection.max_boundary
    # with a cap, collection starts early only where the setting is kept whatever the others decide
    sure = set(select.capped([s.name for s in settings], boundaries, cap)) if cap else None

    def start_collecting(s: Setting) -> None:
        if sure is None or s.name in sure:
            (early[s.name],) = collect.submit(executor, deployed, [s], cfg, round_, attempt, log)

    with clock("select_boundary"):  # and, beside what is left of it, collection where it has decided
        boundary = select.select(executor, deployed, before, settings, cfg, log,
                                 select.parked(history, boundaries, cfg), on_inside=start_collecting, round_=round_)
    if len(boundary) < cfg.frontier.min_settings:  # a boundary run dry: new settings at its edges
        with clock("frontier"):
            growth = frontier_.grow(executor, deployed, before, grid, cfg, round_, timeout_s,
                                    known=[s.name for s in held])
            admitted = measure.measure(executor, deployed, growth.admitted, timeout_s, rollout) if growth.admitted \
                else []
            before, settings, grid = before + admitted, [*settings, *growth.admitted], [*grid, *growth.admitted]
            boundary = [*boundary, *(s.name for s in growth.admitted)]
            log.frontier(growth, admitted)
            if growth.admitted:
                log.boundary(boundary, cfg.secl.tau_low, cfg.secl.tau_high)
    if cap and len(boundary) > cap:  # the rest wait for a later round
        boundary = select.capped(boundary, boundaries, cap, keep=list(early))
        print(f"boundary capped at selection.max_boundary = {cap}: {', '.join(boundary)}")
        log.boundary(boundary, cfg.secl.tau_low, cfg.secl.tau_high)
    if not boundary:
        return end("empty-boundary", f"no setting has {cfg.secl.tau_low} <= SR <= {cfg.secl.tau_high}; "
                   "nothing to learn", before=before)
    chosen = [s for s in settings if s.name in boundary]
    extra = measure.boundary_budget(cfg.verdict.boundary_episodes, cfg.verdict.boundary_pairs, len(boundary))
    with clock("collect"):  # beside it, the verdict's extra "before" episodes: boundary settings get more
        rest = [s for s in chosen if s.name not in early]
        more = dict(zip([s.name for s in rest], collect.submit(executor, deployed, rest, cfg, round_, attempt, log)))
        pending = [early[s.name] if s.name in early else more[s.name] for s in chosen]  # grid order: the dataset's
        rehearsing = rehearse.submit(executor, deployed, rehearse.mastered(before, settings, boundary, cfg), cfg,
                                     round_, attempt, log)
        topup = measure.submit_topup(executor, deployed, before, settings, boundary, extra, rollout)
        dataset = collect.finish(pending, Path(work) / "boundary_successes.npz", timeout_s, log)
        rehearsed = rehearse.mix(dataset, rehearsing, Path(work) / "rehearsed_set.npz", timeout_s)
        before = measure.merge_extensions(before, gather(topup, timeout_s))
    if dataset.episodes == 0:
        return end("no-successes", "collection kept no successful rollout", before=before, boundary=boundary,
                   dataset=dataset)
    if rehearsing:
        log.rehearsed(rehearsed)
        dataset = rehearsed.dataset
    if cfg.collect.replay and replay_from:
        with clock("replay"):
            mixed = replay.mix(dataset, replay_from, cfg.collect.replay, [cfg.train.seed, cfg.replicate, round_,
                                                                         attempt], Path(work) / "training_set.npz")
            log.replayed(mixed)
            dataset = mixed.dataset
    with clock("train_adapter"):
        online_dir = adapt.train(executor, deployed, dataset, cfg, work, log)
    online = None
    if cfg.evaluate_online:
        with clock("evaluate_online"):
            online_policy = adapt.online_model(deployed, online_dir, round_, log)
            online = measure.measure(executor, online_policy, chosen, timeout_s, rollout)
            log.online_measured(online)
    with clock("fuse"):
        candidate = adapt.fuse(deployed, online_dir, cfg, round_, log)
    with clock("evaluate"):  # the videos' jobs first, so they run beside the evaluation, not after it
        pending_videos = videos.submit(executor, deployed, candidate.model, chosen, rollout, log) \
            if cfg.videos else None
        after = measure.evaluate(executor, candidate.model, settings, boundary, extra, timeout_s, rollout)
        log.evaluated(before, after, boundary, online, candidate.artifact_uri)
    if pending_videos is not None:
        with clock("videos"):  # what is left of them once the evaluation is in
            videos.finish(pending_videos, chosen, timeout_s, log)
    with clock("verdict"):  # the gate's test may ask for more episodes of the mastered settings

        def extend(done: list[list[SettingResult]], names: list[str], episodes: int) -> list[list[SettingResult]]:
            return measure.extend_pairs(executor, [deployed, candidate.model], done, settings, names, episodes,
                                        timeout_s, rollout)

        judgement = gate.judge(before, after, boundary, cfg, log, candidate.artifact_uri, extend,
                               families={s.name: s.family for s in grid})
    if held and judgement.promote and round_ % cfg.frontier.held_out_every == 0:
        with clock("held_out"):  # settings no round trains on, every few rounds: the new model
            log.held_out(round_, measure.measure(executor, candidate.model, held, timeout_s, rollout))
    return end("judged", judgement.reason, before=judgement.before, boundary=boundary, dataset=dataset,
               candidate=candidate, after=judgement.after, online=online, judgement=judgement)
