"""The stages of a SECL round, as the flow calls them.

Each stage submits thin tasks (flows/tasks.py) or calls plain functions in sentinel/, then
writes what it produced to the round's MLflow run. Nothing here simulates or trains itself.
"""
from __future__ import annotations

import itertools
import json
import time
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import dask
import numpy as np
import pandas as pd
from mlflow.tracking import MlflowClient

from envs.settings import Setting, SettingsGrid
from flows import lineage, tasks
from reports import forgetting, summary
from sentinel import codeversion, learn, lineagelog, roundlog, tracking, verdict, workers
from sentinel.boundary import SettingResult, select_boundary as boundary_rule
from sentinel.checkpoint import checkpoint_digest
from sentinel.config import COLLECT_BLOCK, LoopConfig, RolloutConfig, SECLConfig, SelectionConfig, collect_block


def grid_settings(grid: SettingsGrid, episodes: int | None) -> list[Setting]:
    if episodes is None:
        return list(grid.settings)
    return [s.model_copy(update={"episodes": episodes}) for s in grid.settings]


def work_dir(cfg: LoopConfig, *parts: str) -> Path:
    d = Path(cfg.work_dir).joinpath(cfg.tracking.model_name, *parts)
    d.mkdir(parents=True, exist_ok=True)
    return d


@dataclass
class Deployed:
    version: str
    round: int                 # the round that produced this version (0 = pretrained base)
    checkpoint: str
    digest: str
    artifact_uri: str
    matrix: pd.DataFrame
    boundary_history: dict[int, list[str]]


@dataclass
class Round:
    run_id: str
    round: int
    parent_run_id: str
    info: dict = field(default_factory=dict)


@dataclass
class Dataset:
    path: str
    digest: str
    episodes: int
    transitions: int


@dataclass
class Candidate:
    checkpoint: str
    digest: str
    artifact_uri: str
    fuse_report: dict


class Clock:
    """Wall time per stage: kept in the round's outcome and logged as `stage_seconds/<stage>`."""

    now = staticmethod(time.perf_counter)

    def __init__(self, client: MlflowClient, rnd: "Round", start: float):
        self.client, self.rnd = client, rnd
        rnd.info["seconds"] = {}
        rnd.info["started"] = start

    def record(self, stage: str, seconds: float) -> None:
        self.rnd.info["seconds"][stage] = seconds
        roundlog.log_step_metrics(self.client, self.rnd.run_id, {f"stage_seconds/{stage}": seconds}, self.rnd.round)

    @contextmanager
    def __call__(self, stage: str):
        t0 = self.now()
        try:
            yield
        finally:
            self.record(stage, self.now() - t0)


# ---------------------------------------------------------------- deploy / runs

def deploy(client: MlflowClient, cfg: LoopConfig) -> Deployed:
    """The version the alias points at, on local disk, with the matrix it continues."""
    mv = tracking.resolve_alias(client, cfg.tracking)
    ckpt = tracking.download_checkpoint(client, mv)
    matrix, history = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    print(f"deploy: {mv.name} v{mv.version} (round {mv.tags.get('round', '0')}) from {ckpt}")
    return Deployed(mv.version, int(mv.tags.get("round", "0")), str(ckpt), checkpoint_digest(ckpt),
                    f"models:/{mv.name}/{mv.version}", matrix, history)


def fork_lineage(client: MlflowClient, cfg: LoopConfig) -> str | None:
    """A lineage with no deployed version and a `tracking.base_model` starts from that model's
    round-0 version: the same logged model registered as its v1 (tags, matrix run and all), under
    the new lineage's writer lock. Returns the new version, or None when nothing was forked."""
    t = cfg.tracking
    if t.base_model is None or tracking.has_alias(client, t):
        return None
    src = tracking.round0_version(client, t.base_model)
    if src is None:
        raise tracking.TrackingError(f"tracking.base_model: '{t.base_model}' has no round-0 version to start lineage "
                                     f"'{t.model_name}' from (run the pretrain flow first)")
    tags = {k: v for k, v in src.tags.items() if k != "secl.key"} | {
        "forked_from": f"{t.base_model}/v{src.version}", "secl.variant": cfg.variant}
    with lineage.writer(t.model_name, cfg.timeouts.lock_s):
        mv = tracking.register(client, t.model_name, src.source, f"{t.model_name}:fork:{t.base_model}:v{src.version}",
                               tags, src.run_id)
        tracking.move_alias(client, t.model_name, t.alias, mv.version)
        matrix, history = tracking.load_matrix(client, src.tags["matrix_run_id"])
        lineagelog.ensure(client, tracking.experiment_id(client, t.experiment), t.model_name, cfg.variant, matrix,
                          history, {0: str(mv.version)})
    print(f"lineage '{t.model_name}' (variant '{cfg.variant}') starts from {t.base_model} v{src.version}: v{mv.version}")
    return str(mv.version)


def check_grid(client: MlflowClient, cfg: LoopConfig, settings: list[Setting]) -> dict[str, list[str]]:
    """How the grid's settings differ from the deployed lineage's matrix; refused unless
    `grid_change: record` (raised before any compute)."""
    mv = tracking.resolve_alias(client, cfg.tracking)
    matrix, _ = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    change = forgetting.grid_change(matrix, [s.name for s in settings])
    if (change["added"] or change["removed"]) and cfg.grid_change == "refuse":
        raise ValueError(
            f"grid: '{cfg.grid}' does not match the settings of lineage '{cfg.tracking.model_name}' "
            f"(v{mv.version}): it adds {change['added'] or 'none'} and drops {change['removed'] or 'none'}. "
            f"Run it as its own lineage (config.tracking.model_name), or set config.grid_change='record' "
            f"to record a grid change in this lineage.")
    return change if (change["added"] or change["removed"]) else {}


def record_grid_change(client: MlflowClient, rnd: "Round", change: dict[str, list[str]] | None) -> None:
    if change:
        client.set_tag(rnd.run_id, "secl.grid_change", json.dumps(change))
        print(f"round {rnd.round}: grid change recorded: added {change['added']}, dropped {change['removed']}")


def open_lineage(client: MlflowClient, cfg: LoopConfig) -> str:
    """The lineage's long-lived run (`sentinel/lineagelog.py`), backfilled from the deployed matrix
    the first time (a store from before lineage runs existed gets one too)."""
    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    found = lineagelog.find(client, exp, cfg.tracking.model_name)
    if found is not None:
        return found
    with lineage.writer(cfg.tracking.model_name, cfg.timeouts.lock_s):
        mv = tracking.resolve_alias(client, cfg.tracking)
        matrix, history = tracking.load_matrix(client, mv.tags["matrix_run_id"])
        rid, _ = lineagelog.ensure(client, exp, cfg.tracking.model_name, cfg.variant, matrix, history,
                                   {int(mv.tags.get("round", "0")): str(mv.version)})
    return rid


def open_parent(client: MlflowClient, cfg: LoopConfig, run_name: str) -> str:
    from prefect.runtime import flow_run

    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    run = client.create_run(exp, run_name=run_name, tags={
        "secl.kind": "loop", "secl.profile": cfg.profile, "secl.variant": cfg.variant,
        "prefect.flow_run_id": str(flow_run.get_id() or ""),
        "mlflow.note.content": f"SECL loop, profile '{cfg.profile}', {cfg.rounds} round(s) on grid '{cfg.grid}'",
        **codeversion.run_tags()})
    tracking.log_params_flat(client, run.info.run_id, cfg)
    return run.info.run_id


def open_round(client: MlflowClient, cfg: LoopConfig, deployed: Deployed, parent_run_id: str) -> Round:
    """The round's MLflow run, tagged with the round subflow's Prefect id (for reconciliation)."""
    from prefect.runtime import flow_run

    k = deployed.round + 1
    exp = tracking.experiment_id(client, cfg.tracking.experiment)
    # rounds from this deployed version whose candidate the gate rejected: this attempt collects on new seeds
    attempt = len(client.search_runs([exp], f"tags.`secl.kind` = 'round' and tags.`secl.status` = 'rejected' and "
                                            f"tags.`secl.model_name` = '{cfg.tracking.model_name}' and "
                                            f"tags.`secl.deployed_version` = '{deployed.version}'"))
    run = client.create_run(exp, run_name=f"round-{k}" + (f"-attempt-{attempt + 1}" if attempt else ""), tags={
        "mlflow.parentRunId": parent_run_id, "secl.kind": "round", "secl.round": str(k),
        "secl.attempt": str(attempt), "secl.variant": cfg.variant, "secl.model_name": cfg.tracking.model_name,
        "secl.deployed_version": deployed.version, "secl.deployed_digest": deployed.digest,
        "prefect.flow_run_id": str(flow_run.get_id() or ""), **codeversion.run_tags()})
    tracking.log_params_flat(client, run.info.run_id, cfg)
    client.log_param(run.info.run_id, "round", str(k))  # a chart axis and a group-by key in the MLflow UI
    print(f"round {k}: MLflow run {run.info.run_id}" + (f" (attempt {attempt + 1}: the gate rejected "
                                                        f"{attempt} candidate(s) of v{deployed.version})" if attempt else ""))
    return Round(run.info.run_id, k, parent_run_id, {"attempt": attempt})


def end_round(client: MlflowClient, rnd: Round, status: str, reason: str, version: str | None = None) -> dict:
    client.set_tag(rnd.run_id, "secl.status", status)
    client.set_tag(rnd.run_id, "secl.reason", reason)
    client.set_terminated(rnd.run_id, "FINISHED")
    print(f"round {rnd.round}: {status} ({reason})")
    info = {k: v for k, v in rnd.info.items() if k != "started"}
    if "started" in rnd.info:
        info["round_seconds"] = Clock.now() - rnd.info["started"]
    return {"round": rnd.round, "status": status, "reason": reason, "version": version,
            "run_id": rnd.run_id, **info}


def _mark_failed(client: MlflowClient, run_id: str, error: BaseException) -> None:
    """Best effort: the original error is what the caller re-raises, even if MLflow is down too
    (the next run's reconciliation then marks the run FAILED)."""
    try:
        client.set_tag(run_id, "secl.status", "failed")
        client.set_tag(run_id, "secl.error", f"{type(error).__name__}: {error}"[:4000])
        client.set_terminated(run_id, "FAILED")
    except Exception as e:  # noqa: BLE001
        print(f"could not mark MLflow run {run_id} FAILED ({e}); the next flow run will reconcile it")


def fail_round(client: MlflowClient, rnd: Round, error: BaseException) -> None:
    _mark_failed(client, rnd.run_id, error)


def fail_parent(client: MlflowClient, parent_run_id: str, error: BaseException) -> None:
    _mark_failed(client, parent_run_id, error)


# ---------------------------------------------------------------- measure / select

def wait(futures: list, timeout_s: float) -> list:
    """Results of fan-out futures; a task's own timeout fires first (twice, with its retry), this
    bounds a worker that cannot be interrupted at all."""
    return [f.result(timeout=2 * timeout_s + 120) for f in futures]


_SUBMITTED = itertools.count()


def submit_in_order(submit):
    """`submit()` (a task's `.submit(...)`) with a Dask priority below every earlier submission's,
    so the scheduler starts tasks in the order the flow submits them. Without it Dask treats
    submissions less than `fifo_timeout` (100 ms) apart as simultaneous and breaks the tie
    arbitrarily: a round's longest collection task could start last and run alone at the end.
    Other task runners ignore the annotation."""
    with dask.annotate(priority=-next(_SUBMITTED)):
        return submit()


def longest_first(settings: list[Setting]) -> list[int]:
    """Indices of `settings`, the most env steps a task can take first (failures run to the limit)."""
    return sorted(range(len(settings)), key=lambda i: -settings[i].max_episode_steps * settings[i].episodes)


def submit_measures(checkpoint: str, digest: str, jobs: list[tuple[Setting, int]], artifact_uri: str | None,
                    timeout_s: float, rollout: RolloutConfig | None = None, rule: dict | None = None) -> list:
    """One cached `measure` task per (setting, first seed offset) job, submitted longest first
    and started in that order (`submit_in_order`), so a long setting does not start last; the
    futures, in job order."""
    code, _ = codeversion.current()
    task_ = tasks.bounded(tasks.measure, timeout_s)
    order = longest_first([s for s, _ in jobs])
    futures = {i: submit_in_order(lambda i=i: task_.submit(checkpoint, digest, jobs[i][0], jobs[i][0].episodes, code,
                                                          artifact_uri, rollout, rule, jobs[i][1])) for i in order}
    return [futures[i] for i in range(len(jobs))]


def _describe(results: list[SettingResult]) -> None:
    for r in results:
        print(f"  {r.describe()}; reasoned on {r.reasoning_fraction:.0%} of calls")
        for line in r.thoughts[:6]:
            print(f"      {line}")


def measure(checkpoint: str, digest: str, settings: list[Setting], artifact_uri: str | None,
            timeout_s: float, rollout: RolloutConfig | None = None, rule: dict | None = None,
            seed_offset: int = 0) -> list[SettingResult]:
    """SR per setting, one task per setting on the Dask task runner (cached on the code version);
    with a sequential `rule`, each setting stops once its boundary class is decided."""
    results = wait(submit_measures(checkpoint, digest, [(s, seed_offset) for s in settings], artifact_uri,
                                   timeout_s, rollout, rule), timeout_s)
    _describe(results)
    return results


def extension_jobs(have: dict[str, int], settings: list[Setting], names: list[str],
                   episodes: int) -> list[tuple[Setting, int]]:
    """The top-up of each setting in `names` from the `have[name]` evaluation episodes it has to
    `episodes`: the seeds right after those (a setting with enough already needs none)."""
    return [(s.model_copy(update={"episodes": episodes - have[s.name]}), have[s.name]) for s in settings
            if s.name in names and have[s.name] < episodes]


def merge_extensions(results: list[SettingResult], more: list[SettingResult]) -> list[SettingResult]:
    extra = {r.setting: r for r in more}
    return [r.merged(extra[r.setting]) if r.setting in extra else r for r in results]


def evaluate(checkpoint: str, digest: str, artifact_uri: str | None, settings: list[Setting], names: list[str],
             episodes: int, timeout_s: float, rollout: RolloutConfig | None = None) -> list[SettingResult]:
    """`measure` of every setting, and the settings in `names` topped up to `episodes` evaluation
    episodes (the seeds right after the grid's), all submitted at once. One cached task per
    setting and count, so the same model's extension is simulated once, and the next round's
    "before" reuses this round's "after"."""
    jobs = [(s, 0) for s in settings]
    ext = extension_jobs({s.name: s.episodes for s in settings}, settings, names, episodes)
    futures = submit_measures(checkpoint, digest, jobs + ext, artifact_uri, timeout_s, rollout)
    done = wait(futures, timeout_s)
    merged = merge_extensions(done[: len(jobs)], done[len(jobs):])
    _describe(merged)
    return merged


def log_measure(client: MlflowClient, rnd: Round, before: list[SettingResult]) -> None:
    roundlog.log_results(client, [rnd.run_id], before, step=rnd.round, prefix="measure/sr")
    roundlog.log_thoughts(client, rnd.run_id, before, rnd.round, "measure")


def measure_for_selection(client: MlflowClient, rnd: Round, deployed: Deployed, settings: list[Setting],
                          cfg: LoopConfig) -> list[SettingResult]:
    """`selection.rule = sequential`: each setting on the selection seed block, stopped by the
    SPRT once its class is decided; logs `select/sr/*`, `select/episodes/*` and the fraction of
    the fixed budget used."""
    rule = {"tau_low": cfg.secl.tau_low, "tau_high": cfg.secl.tau_high, "delta": cfg.selection.delta,
            "alpha": cfg.selection.alpha}
    results = measure(deployed.checkpoint, deployed.digest, settings, deployed.artifact_uri, cfg.timeouts.task_s,
                      cfg.rollout, rule, cfg.selection.seed_offset)
    used, budget = sum(r.episodes for r in results), sum(s.episodes for s in settings)
    roundlog.log_results(client, [rnd.run_id], results, step=rnd.round, prefix="select/sr")
    roundlog.log_step_metrics(client, rnd.run_id, {f"select/episodes/{r.setting}": r.episodes for r in results}
                              | {"select/episode_fraction": used / budget}, rnd.round)
    print(f"sequential selection: {used} of {budget} episodes ({used / budget:.0%} of the fixed budget)")
    return results


def select_boundary(client: MlflowClient, rnd: Round, results: list[SettingResult], cfg: SECLConfig,
                    selection: SelectionConfig | None = None, settings: list[Setting] | None = None) -> list[str]:
    """The settings in [tau_low, tau_high]; for a sequential `selection` (with the `settings`
    measured, for their budgets) the class its SPRT decided, the point estimate's only at the cap."""
    if selection is None:
        boundary = boundary_rule(results, cfg.tau_low, cfg.tau_high)
    else:
        from sentinel.sequential import sequential_boundary

        boundary = sequential_boundary(results, cfg.tau_low, cfg.tau_high, selection.delta, selection.alpha,
                                       {s.name: s.episodes for s in settings or []})
    client.set_tag(rnd.run_id, "secl.boundary", ",".join(boundary) or "(empty)")
    roundlog.log_step_metrics(client, rnd.run_id, {"boundary_size": len(boundary)}, rnd.round)
    rnd.info["boundary"] = boundary
    print(f"boundary ({cfg.tau_low} <= SR <= {cfg.tau_high}): {boundary or 'none'}")
    return boundary


# ---------------------------------------------------------------- collect

def collect(client: MlflowClient, rnd: Round, deployed: Deployed, settings: list[Setting],
            cfg: LoopConfig) -> Dataset:
    return finish_collect(client, rnd, deployed, cfg, submit_collect(client, rnd, deployed, settings, cfg))


def submit_collect(client: MlflowClient, rnd: Round, deployed: Deployed, settings: list[Setting],
                   cfg: LoopConfig) -> list:
    """One cached `collect` task per boundary setting, on the round's block of collection seeds."""
    code, _ = codeversion.current()
    task_ = tasks.bounded(tasks.collect, cfg.timeouts.task_s)
    # every round (with collect.fresh_starts) and every retry after a rejected candidate collects on new starts
    block = collect_block(rnd.round, rnd.info.get("attempt", 0), cfg.collect.fresh_starts)
    collect_cfg = cfg.collect.model_copy(update={"seed_offset": cfg.collect.seed_offset + block * COLLECT_BLOCK})
    client.log_param(rnd.run_id, "collect.seed_block", str(block))
    # longest first, as measure: a setting's episodes run to its step limit when they fail
    order = longest_first(settings)
    futures = {i: submit_in_order(lambda i=i: task_.submit(deployed.checkpoint, deployed.digest, settings[i],
                                                          collect_cfg, code, deployed.artifact_uri, cfg.rollout))
               for i in order}
    return [futures[i] for i in range(len(settings))]


def finish_collect(client: MlflowClient, rnd: Round, deployed: Deployed, cfg: LoopConfig, futures: list) -> Dataset:
    """The collected rollouts of `submit_collect`'s tasks, logged and saved as the round's dataset."""
    stats = wait(futures, cfg.timeouts.task_s)
    rollouts = [r for st in stats for r in st.rollouts]
    per_setting: dict[str, float] = {}
    for st in stats:
        per_setting |= {f"collect/kept/{st.setting}": st.kept, f"collect/successes/{st.setting}": st.successes,
                        f"collect/kept_failures/{st.setting}": st.kept_failures,
                        f"collect/relabelled/{st.setting}": st.relabelled,
                        f"collect/starts/{st.setting}": st.starts,
                        f"collect/always_success_starts/{st.setting}": st.always_success_starts,
                        f"collect/never_success_starts/{st.setting}": st.never_success_starts}
        if st.varying_start_fraction is not None:
            per_setting[f"collect/varying_start_fraction/{st.setting}"] = st.varying_start_fraction
        vary = "n/a" if st.varying_start_fraction is None else f"{st.varying_start_fraction:.2f}"
        fails = f" and {st.kept_failures} failures (with advantages)" if st.kept_failures else ""
        fails += f" and {st.relabelled} failures relabelled with the goal they reached" if st.relabelled else ""
        print(f"  collect {st.setting}: kept {st.kept - st.kept_failures - st.relabelled} of {st.successes} successes"
              f"{fails} from "
              f"{st.starts} starts; outcome varies across attempts on {vary} of starts")
    roundlog.log_step_metrics(client, rnd.run_id, per_setting | {"collect/kept": len(rollouts)}, rnd.round)
    rnd.info["collect"] = {st.setting: {"kept": st.kept, "varying": st.varying_start_fraction} for st in stats}
    path = workers.save_rollouts(rollouts, work_dir(cfg, f"from-v{deployed.version}") / "boundary_successes.npz")
    if not rollouts:
        return Dataset(str(path), "", 0, 0)
    features = {"obs": np.concatenate([r.obs for r in rollouts]),
                "actions": np.concatenate([r.actions for r in rollouts]),
                "steps": np.array([r.steps for r in rollouts], np.int64)}
    if any(r.advantage is not None for r in rollouts):  # 'advantage': failures are in it too
        features |= {"success": np.array([r.success for r in rollouts], bool),
                     "advantage": np.array([r.advantage for r in rollouts], np.float64)}
    from sentinel.data import arrays_digest

    with np.load(path) as saved:  # the training cache key: every element of every array train_adapter reads
        full = arrays_digest(saved)
    digest = tracking.log_dataset(client, rnd.run_id, features, name=f"boundary-successes-round-{rnd.round}",
                                  source=str(Path(path).resolve()), digest=full)
    client.log_artifact(rnd.run_id, str(path), "dataset")
    transitions = int(sum(r.steps for r in rollouts))
    print(f"dataset: {len(rollouts)} trajectories, {transitions} transitions, digest {digest}")
    return Dataset(str(path), digest, len(rollouts), transitions)


# ---------------------------------------------------------------- train / fuse

def training_objective(cfg: LoopConfig) -> dict | None:
    """'advantage' collection keeps failures: its rows train on FPO's objective, never by imitation."""
    if cfg.collect.strategy != "advantage":
        return None
    return {"objective": "fpo", "clip": cfg.collect.clip, "draws": cfg.collect.draws}


def train_adapter(client: MlflowClient, rnd: Round, deployed: Deployed, dataset: Dataset, cfg: LoopConfig) -> str:
    out_dir = work_dir(cfg, f"from-v{deployed.version}", dataset.digest)
    args = (deployed.checkpoint, deployed.digest, dataset.path, dataset.digest, cfg.lora.model_dump(),
            cfg.train.model_dump(), cfg.secl.beta, codeversion.current()[0], str(out_dir), rnd.run_id,
            client.tracking_uri, cfg.collect.rows, training_objective(cfg))
    out = tasks.train_adapter(*args)
    if not Path(out["online_dir"]).exists():  # a cached result whose files are gone (another machine, a clean-up)
        out = tasks.train_adapter.with_options(refresh_cache=True)(*args)
    if not any(k.startswith("train/") for k in client.get_run(rnd.run_id).data.metrics):
        # a cached adapter (a rerun, or the same data and code in another run): log its curves here too
        log = roundlog.train_logger(client, rnd.run_id, "train")
        for step, metrics in out["history"]:
            log(metrics, step)
        client.set_tag(rnd.run_id, "secl.train_cached", "true")
        print(f"train: reused the cached adapter of identical inputs ({len(out['history'])} logged points)")
    return out["online_dir"]


def fuse(client: MlflowClient, rnd: Round, deployed: Deployed, online_dir: str, cfg: LoopConfig) -> Candidate:
    """EMA-fuse the online adapter into the offline one; log both adapters and the candidate model."""
    model = learn.load_with_online(deployed.checkpoint, online_dir)
    ckpt, report = learn.fuse_into_checkpoint(deployed.checkpoint, model, cfg.secl.alpha, cfg.secl.rank_cap,
                                              Path(online_dir).parent / "candidate", rnd.round, cfg.secl.fusion)
    rep = report.as_dict() if hasattr(report, "as_dict") else dict(vars(report))
    scalars = {f"fuse/{k}": float(v) for k, v in rep.items() if isinstance(v, (int, float))}
    roundlog.log_step_metrics(client, rnd.run_id, scalars, rnd.round)
    client.log_dict(rnd.run_id, json.loads(json.dumps(rep, default=str)), "adapters/fuse_report.json")
    client.log_artifacts(rnd.run_id, online_dir, "adapters/online")
    client.log_artifacts(rnd.run_id, str(Path(ckpt) / "offline"), "adapters/offline")
    model_uri = tracking.log_policy(rnd.run_id, Path(ckpt))
    print(f"fuse: {cfg.secl.fusion}, alpha={cfg.secl.alpha}; " + ", ".join(f"{k}={v:.3g}" for k, v in scalars.items()))
    return Candidate(str(ckpt), checkpoint_digest(ckpt), model_uri, rep)


def evaluate_online(client: MlflowClient, rnd: Round, deployed: Deployed, online_dir: str,
                    settings: list[Setting], timeout_s: float,
                    rollout: RolloutConfig | None = None) -> list[SettingResult]:
    """SR of W_deploy + Delta W_online (no fusion) on the boundary settings: `online_sr/*`. The
    merged checkpoint is logged to the round run, so workers on other machines fetch it."""
    ckpt = learn.save_with_online_merged(deployed.checkpoint, online_dir, Path(online_dir).parent / "online_merged",
                                         rnd.round)
    client.log_artifacts(rnd.run_id, str(ckpt), "evaluation/online_policy")
    uri = f"runs:/{rnd.run_id}/evaluation/online_policy"
    results = measure(str(ckpt), checkpoint_digest(ckpt), settings, uri, timeout_s, rollout)
    roundlog.log_results(client, [rnd.run_id], results, step=rnd.round, prefix="online_sr")
    return results


# ---------------------------------------------------------------- evaluate / register

def log_evaluation(client: MlflowClient, rnd: Round, deployed: Deployed, before: list[SettingResult],
                   after: list[SettingResult], boundary: list[str],
                   online_results: list[SettingResult] | None = None, model_uri: str | None = None) -> pd.DataFrame:
    """Log the candidate's SR (also on its LoggedModel, `model_uri`), append its row to the deployed
    matrix, log forgetting and the before / after (/ unfused online) table; returns the new matrix."""
    mid = roundlog.model_id(model_uri)
    roundlog.log_results(client, [rnd.run_id, rnd.parent_run_id], after, step=rnd.round, model_id=mid)
    roundlog.log_thoughts(client, rnd.run_id, after, rnd.round, "evaluate")
    matrix = forgetting.with_row(deployed.matrix, rnd.round, {r.setting: r.sr for r in after})
    roundlog.log_round_metrics(client, [rnd.run_id, rnd.parent_run_id], matrix, rnd.round, model_id=mid)
    table = summary.before_after_table(before, after, boundary, online_results)
    client.log_table(rnd.run_id, data=table, artifact_file="evaluation/before_after.json")
    rnd.info["before_after"] = table.to_dict(orient="records")
    for rec in table.itertuples():
        if rec.boundary:
            unfused = "" if not rec.ci_online_unfused else \
                f"   (online adapter unfused: {rec.sr_online_unfused:.2f} {rec.ci_online_unfused})"
            print(f"  {rec.setting}: {rec.sr_before:.2f} {rec.ci_before} -> {rec.sr_after:.2f} {rec.ci_after}{unfused}")
    return matrix


def submit_videos(client: MlflowClient, rnd: Round, deployed: Deployed, candidate: Candidate,
                  settings: list[Setting], cfg: LoopConfig) -> list | None:
    """One `video` task per boundary setting: its first held-out episode, deployed model then
    candidate. Submitted before the candidate's evaluation, so the videos (among the round's
    longest tasks: a worker's first rendering env takes seconds to start) run beside it rather than
    after it. None, with a warning and tag `secl.video_error`, where they cannot be submitted."""
    try:
        code = codeversion.current()[0]
        task_ = tasks.bounded(tasks.video, cfg.timeouts.task_s)
        futures = {i: submit_in_order(lambda s=settings[i]: task_.submit(
                       [deployed.checkpoint, candidate.checkpoint], [deployed.digest, candidate.digest], s, s.seed,
                       code, [deployed.artifact_uri, candidate.artifact_uri], cfg.rollout))
                   for i in longest_first(settings)}
        return [futures[i] for i in range(len(settings))]
    except Exception as e:  # noqa: BLE001
        _video_error(client, rnd, e)
        return None


def log_videos(client: MlflowClient, rnd: Round, deployed: Deployed, settings: list[Setting],
               pending: list | None, cfg: LoopConfig) -> int:
    """Wait for `submit_videos`' tasks and log their MP4s to the round run's `videos/`
    (`<setting>__before-v<k>__<outcome>.mp4`, `<setting>__after__<outcome>.mp4`). A video that
    cannot be made is a warning (tag `secl.video_error`), never a failed round."""
    import tempfile

    if pending is None:
        return 0
    try:
        results = wait(pending, cfg.timeouts.task_s)
    except Exception as e:  # noqa: BLE001
        _video_error(client, rnd, e)
        return 0
    n = 0
    with tempfile.TemporaryDirectory() as tmp:
        for s, videos in zip(settings, results):
            for label, v in zip((f"before-v{deployed.version}", "after"), videos):
                path = Path(tmp) / f"{s.name}__{label}__{'success' if v.success else 'failure'}.mp4"
                path.write_bytes(v.mp4)
                n += 1
        client.log_artifacts(rnd.run_id, tmp, "videos")
    print(f"videos: {n} episodes of {len(settings)} boundary settings logged to videos/")
    return n


def _video_error(client: MlflowClient, rnd: Round, e: Exception) -> None:
    client.set_tag(rnd.run_id, "secl.video_error", f"{type(e).__name__}: {e}"[:4000])
    print(f"WARNING: no videos this round ({type(e).__name__}: {e})")


@dataclass
class Judgement:
    promote: bool
    reason: str
    table: pd.DataFrame


def judge(client: MlflowClient, rnd: Round, cfg: LoopConfig, deployed: Deployed, before: list[SettingResult],
          after: list[SettingResult], boundary: list[str], model_uri: str | None = None) -> Judgement:
    """The paired verdict (candidate vs deployed, same held-out seeds) and the promotion gate.

    Logs the per-episode outcomes of both models (`evaluation/episodes.json`), the verdict table
    per setting and pooled over the boundary and the mastered settings (`evaluation/verdict.json`),
    and `verdict/<group>/*` metrics. The gate promotes unless the pooled paired SR of the settings
    the deployed model had mastered dropped by more than `gate.max_drop`."""
    pairs = verdict.pair(before, after)
    mastered = [r.setting for r in before if r.sr >= cfg.gate.mastered and r.setting not in boundary]
    table = verdict.verdict_table(pairs, {"boundary": boundary, "mastered": mastered}, cfg.verdict.bootstrap)
    episodes = pd.concat([verdict.outcomes_table(before, f"v{deployed.version}"),
                          verdict.outcomes_table(after, "candidate")], ignore_index=True)
    client.log_table(rnd.run_id, data=episodes, artifact_file="evaluation/episodes.json")
    client.log_table(rnd.run_id, data=table, artifact_file="evaluation/verdict.json")
    metrics: dict[str, float] = {}
    for row in table.to_dict("records"):
        if row["pooled"]:
            metrics |= {f"verdict/{row['scope']}/{k}": float(row[k])
                        for k in ("diff", "ci_low", "ci_high", "p_value", "n", "discordance", "sr_before", "sr_after")}
        else:
            metrics[f"verdict/diff/{row['scope']}"] = float(row["diff"])
    roundlog.log_step_metrics(client, rnd.run_id, metrics, rnd.round, roundlog.model_id(model_uri))
    pooled = {row["scope"]: row for row in table[table.pooled].to_dict("records")}
    for scope in ("boundary", "mastered"):
        if scope in pooled:
            r = pooled[scope]
            print(f"verdict {scope} ({r['settings']} settings, {r['n']} paired episodes): {r['sr_before']:.3f} -> "
                  f"{r['sr_after']:.3f}, {r['diff']:+.3f} [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}], "
                  f"{r['gained']} gained / {r['lost']} lost, McNemar p = {r['p_value']:.3g}")
    rnd.info["verdict"] = {k: {f: v[f] for f in ("diff", "ci_low", "ci_high", "p_value", "n", "settings")}
                           for k, v in pooled.items()}
    drop = -pooled["mastered"]["diff"] if "mastered" in pooled else 0.0
    if not cfg.gate.enabled:
        return Judgement(True, "gate disabled", table)
    if drop > cfg.gate.max_drop + 1e-12:
        m = pooled["mastered"]
        return Judgement(False, f"mastered settings lost {drop:.3f} pooled (paired, {m['n']} episodes, 95% CI of the "
                         f"change [{m['ci_low']:+.3f}, {m['ci_high']:+.3f}]) > gate.max_drop {cfg.gate.max_drop}",
                         table)
    return Judgement(True, f"mastered settings changed by {-drop:+.3f} pooled (gate.max_drop {cfg.gate.max_drop})",
                     table)


def register(client: MlflowClient, rnd: Round, cfg: LoopConfig, deployed: Deployed, candidate: Candidate,
             dataset: Dataset, matrix: pd.DataFrame, judgement: Judgement | None = None) -> str:
    """Register the candidate; move the alias to it unless the gate rejected it (then the version
    is tagged `secl.rejected` with the reason, and the alias stays on the deployed version)."""
    history = {**deployed.boundary_history, rnd.round: rnd.info.get("boundary", [])}
    tracking.log_matrix(client, rnd.run_id, matrix, history)
    tags = tracking.versions_tags(rnd.round, dataset.digest) | {
        "matrix_run_id": rnd.run_id, "parent_version": deployed.version, "checkpoint_digest": candidate.digest,
        "secl.variant": cfg.variant}
    promote = judgement is None or judgement.promote
    if not promote:
        tags |= {"secl.rejected": "true", "secl.rejected_reason": judgement.reason}
    key = f"{cfg.tracking.model_name}:v{deployed.version}:round-{rnd.round}:{candidate.digest}"
    name, alias = cfg.tracking.model_name, cfg.tracking.alias
    with lineage.writer(name, cfg.timeouts.lock_s):
        now = tracking.alias_version(client, name, alias)
        if str(now) != str(deployed.version):
            raise tracking.TrackingError(
                f"'{name}@{alias}' moved from v{deployed.version} to v{now} while round {rnd.round} ran (another "
                f"writer: pretrain/offline with force=true, or a second loop); this round's candidate was not "
                f"registered. Rerun secl/loop to start a round from v{now}.")
        mv = tracking.register(client, name, candidate.artifact_uri, key, tags, rnd.run_id)
        if promote:
            tracking.move_alias(client, name, alias, mv.version)
            lineagelog.record(client, tracking.experiment_id(client, cfg.tracking.experiment), name, cfg.variant,
                              matrix, history, rnd.round, str(mv.version))
    tracking.describe_model(client, candidate.artifact_uri, cfg, {"round": str(rnd.round), "variant": cfg.variant,
                            "parent_version": deployed.version, "dataset_digest": dataset.digest})
    client.set_tag(rnd.run_id, "secl.registered_version", mv.version)
    if not promote:
        client.set_tag(rnd.run_id, "secl.rejected_version", mv.version)
    return str(mv.version)


def close_parent(client: MlflowClient, cfg: LoopConfig, parent_run_id: str, outcomes: list[dict]) -> str:
    mv = tracking.resolve_alias(client, cfg.tracking)
    matrix, history = tracking.load_matrix(client, mv.tags["matrix_run_id"])
    tracking.log_matrix(client, parent_run_id, matrix, history)
    client.log_dict(parent_run_id, {"rounds": outcomes}, "rounds.json")
    publish_report(client, cfg, parent_run_id, matrix)
    client.set_terminated(parent_run_id, "FINISHED")
    return summary.summary_markdown(cfg, outcomes, matrix, history, mv.version)


def report_url(client: MlflowClient, run_id: str, path: str) -> str:
    """Where a person opens a run's artifact: the MLflow UI's artifact view on a tracking server, the
    file itself on a local store."""
    uri = client.tracking_uri
    run = client.get_run(run_id)
    if uri.startswith(("http://", "https://")):
        return tracking.ui_url(uri, run.info.experiment_id, run_id, f"artifacts/{path}")
    return f"{run.info.artifact_uri.rstrip('/')}/{path}"


def publish_report(client: MlflowClient, cfg: LoopConfig, parent_run_id: str, matrix: pd.DataFrame) -> str | None:
    """The experiment's HTML report (reports/), logged to the parent run as `report/secl_report.html`,
    with a Prefect link artifact to it and a table artifact of the matrix. Everything the rounds
    produced is logged before this; a report that cannot be built is a warning, tagged
    `secl.report_error` on the parent run, not a failed flow."""
    from prefect.artifacts import create_link_artifact, create_table_artifact

    from reports import report

    try:
        path = report.write(client, cfg.tracking.experiment, work_dir(cfg, "reports", parent_run_id),
                            cfg.tracking.alias)
        client.log_artifact(parent_run_id, str(path), "report")
    except Exception as e:  # noqa: BLE001
        client.set_tag(parent_run_id, "secl.report_error", f"{type(e).__name__}: {e}"[:4000])
        print(f"WARNING: the report was not written ({type(e).__name__}: {e}); the rounds are logged as usual")
        return None
    url = report_url(client, parent_run_id, f"report/{report.FILENAME}")
    create_link_artifact(link=url, link_text="SECL report", key="secl-report",
                         description=f"HTML report of experiment '{cfg.tracking.experiment}' (every lineage)")
    table = [{"setting": s, **{f"round {r}": None if pd.isna(matrix.at[r, s]) else round(float(matrix.at[r, s]), 3)
                               for r in matrix.index}} for s in matrix.columns]
    create_table_artifact(table=table, key="secl-matrix",
                          description=f"Held-out SR per setting and round of lineage '{cfg.tracking.model_name}'")
    print(f"report: {url}")
    return url
