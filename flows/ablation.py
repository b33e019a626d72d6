"""Flow `ablation` (deployment `arms`): arms x rounds of the SECL loop, then one paired verdict.

    prefect deployment run ablation/arms -p 'arms=["default","plain_lora","control","none"]' -p rounds=3

Each arm is its own lineage (`<prefix>-<arm>`, `variant` = the arm), forked from the round-0
version (W_base) of `tracking.model_name`, run as `secl` subflows arm after arm. A resumed run
skips an arm's finished rounds (finished or rejected round runs of that variant), so the same
deployment run again after a crash, or with more arms, continues where it stopped. The main
lineage's alias is never moved. Arms:

- `default`: the profile as it is (own successes plus failures relabelled with the goal they
  reached, `collect.hindsight`; kept rollouts and 24 failures per setting labelled from their
  states for the reasoner, `collect.state_labels`; adapters on every layer with the action
  context anchored, `lora.scope: all`, `train.context_anchor`);
- `successes_only`: the same without relabelled failures;
- `placebo`: the same relabelled failures, cut at the same steps, each labelled with a goal it
  did not reach (another relabelled episode's; `collect.hindsight_placebo`);
- `reverse`: the default plus a reverse curriculum on stacking (`collect.reverse_starts` 12:
  attempts restarted from points along the policy's own successful stacking episodes);
- `any_goal`: the default with relabelled goals anywhere the cube came to rest, not only inside
  the setting's goal support (`collect.hindsight_support` false);
- `branch`: the default plus failure branches on stacking (`collect.branch_failures` 24: the
  policy's own failed stacking attempts continued with fresh noise from 20% of the step limit);
- `balanced`: the default with every boundary setting's rows drawn equally often in training
  (`train.balance: setting`; the pick settings' many kept successes otherwise fill most batches);
- `lagged`: the default with rows whose memory lags the state (`train.memory_lag` 2: each row of a
  kept rollout also trains under the memory before its last one and two thought changes, so the
  action expert finishes a subtask the reasoner has not yet moved on from);
- `action_only`: the default before state labels (the `reasoner` arm of docs/results.md became
  the default): no state labels, no reasoner failures, adapters on the action expert alone on frozen
  contexts (`collect.state_labels` false, `collect.reasoner_failures` 0, `lora.scope: action`,
  `train.context_anchor` 0): what the reasoner's labels buy;
- `e64`: the default with 64 of each batch's 256 rows through the trainable encoder
  (`train.encoder_rows`; the others train the action expert on cached contexts): its cost;
- `plain_lora`: the same with beta = 0 (no orthogonality penalty);
- `paper`: the `paper` profile (every success, adapters on every layer, alpha 0.9);
- `control`: the positive control, `collect.strategy: expert` (EC-Gen episodes);
- `advantage`: `collect.strategy: advantage` (failures kept with per-start advantages, FPO);
- `sharpen`: no training; W_base sampled at the temperature (of `SHARPEN_TEMPERATURES`) whose
  boundary SR on the dev block comes closest to the first learning arm's final model's there
  (`match_temperature`), then evaluated like the others: what sharpening alone buys;
- `none`: no SECL; W_base evaluated a second time on the same seeds (the simulator's A/A; the
  re-collect A/A, replicate against replicate, is `recollect_aa`).

After the rounds, W_base and each arm's deployed version run the same held-out seeds (the
evaluation block): the round-0 boundary settings (W_base's own round-0 measurement inside the band,
`round0_groups`) with `verdict.boundary_episodes` episodes, the other settings with the grid's count. A model already
judged by this evaluation (same weights, budget, rollout config and code) is served from
`<work_dir>/ablation-final/`. The experiment gets an `ablation` run: Table 4 (every deployed
round of every arm against W_base, paired) as the MLflow table `ablation/table4.json`, the final
verdict per arm as `ablation/final.json`, and metrics `<arm>/boundary_gain`, `<arm>/mastered_drop`.
"""
from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from prefect import flow

from envs import seeds
from envs.settings import load_grid
from flows import runs as runs_
from reports.results import config_digest
from sentinel import tracking
from sentinel.boundary import in_band
from sentinel.config import NO_STATE_LABELS, PAPER_ALGORITHM, LoopConfig, TrackingConfig, loop_config
from sentinel.secl.executor import Pool
from sentinel.secl.measure import grid_settings, measure_budget

if TYPE_CHECKING:
    import pandas as pd

ARMS = ("default", "successes_only", "placebo", "any_goal", "reverse", "branch", "balanced", "lagged", "action_only",
        "e64", "plain_lora", "paper", "control", "advantage", "sharpen", "none")
NO_ROUNDS = ("sharpen", "none")  # arms that are W_base itself, no lineage of their own
SHARPEN_TEMPERATURES = (0.75, 0.5, 0.3)
"""The temperatures the sharpening control tries on the dev block (`bench.temperature`'s range)."""
ACTION_ONLY = {**NO_STATE_LABELS, "lora.scope": "action", "train.context_anchor": 0.0}  # E_act alone, frozen contexts
ARM_CHANGES: dict[str, dict[str, Any]] = {  # each arm: the fields it changes on the ablation's profile
    "default": {},
    "successes_only": {"collect.hindsight": 0},
    "placebo": {"collect.hindsight_placebo": True},
    "any_goal": {"collect.hindsight_support": False},
    "reverse": {"collect.reverse_starts": 12},
    "branch": {"collect.branch_failures": 24},
    "balanced": {"train.balance": "setting"},
    "lagged": {"train.memory_lag": 2},
    "action_only": ACTION_ONLY,
    "e64": {"train.encoder_rows": 64},
    "plain_lora": {"secl.beta": 0.0},
    "paper": PAPER_ALGORITHM,
    # these two learn from no relabelled failure and no state label (EC-Gen's episodes carry the expert's labels)
    "control": {"collect.hindsight": 0, "collect.strategy": "expert", **NO_STATE_LABELS},
    "advantage": {"collect.hindsight": 0, "collect.strategy": "advantage", **ACTION_ONLY},
}
SMOKE_PAPER = {"collect.starts": 8, "collect.budget": 8}  # the paper arm's collection on the smoke grid
DEFAULT_ARMS = ["default", "plain_lora", "control", "none"]


def check_arms(arms: list[str], rounds: int, replicates: int = 1, final: str = "dev", retries: int = 0,
               control_replicates: int | None = None) -> None:
    """Bad arms, rounds, replicates, final block or retries: an error naming the field and the value,
    before anything runs."""
    if not arms:
        raise ValueError("ablation.arms: empty; name at least one of " + ", ".join(ARMS))
    if bad := [a for a in arms if a not in ARMS]:
        raise ValueError(f"ablation.arms: unknown {bad} (known: {', '.join(ARMS)})")
    if len(set(arms)) != len(arms):
        raise ValueError(f"ablation.arms: an arm is named twice in {arms}")
    if rounds < 1:
        raise ValueError(f"ablation.rounds must be >= 1, got {rounds}")
    if not 1 <= replicates <= seeds.REPLICATES:
        raise ValueError(f"ablation.replicates must be in [1, {seeds.REPLICATES}], got {replicates}")
    if control_replicates is not None and not 1 <= control_replicates <= replicates:
        raise ValueError(f"ablation.control_replicates must be in [1, replicates = {replicates}], "
                         f"got {control_replicates}")
    if "sharpen" in arms and all(a in NO_ROUNDS for a in arms):
        raise ValueError(f"ablation.arms: 'sharpen' matches a learning arm's gain; name one too, got {arms}")
    if not 0 <= retries < seeds.ATTEMPTS:
        raise ValueError(f"ablation.retries must be in [0, {seeds.ATTEMPTS - 1}], got {retries}")
    if final not in seeds.BLOCKS:
        raise ValueError(f"ablation.final must be one of {', '.join(seeds.BLOCKS)}, got {final!r}")


def replicate_name(arm: str, replicate: int) -> str:
    """An arm's replicate as a variant and lineage suffix: the arm itself for replicate 0, `<arm>-r<k>`."""
    return arm if replicate == 0 else f"{arm}-r{replicate}"


def arm_overrides(arm: str, profile: str, base: TrackingConfig, rounds: int, prefix: str | None = None,
                  replicate: int = 0) -> dict[str, Any]:
    """The fields one replicate of an arm changes on `profile`: its algorithm (`ARM_CHANGES`), its
    replicate (own collection seeds and training seed) and its own lineage `<prefix>-<name>`, forked
    from `base.model_name` (`name`: `replicate_name`)."""
    changes = {**ARM_CHANGES[arm], **(SMOKE_PAPER if arm == "paper" and profile == "smoke" else {})}
    name = replicate_name(arm, replicate)
    lineage = base.model_dump() | {"model_name": f"{prefix or base.model_name}-{name}", "base_model": base.model_name}
    return {**changes, "variant": name, "replicate": replicate, "rounds": rounds, "tracking": lineage}


def arm_config(arm: str, profile: str, base: TrackingConfig, rounds: int, prefix: str | None = None,
               overrides: dict[str, Any] | None = None, replicate: int = 0) -> LoopConfig:
    """The loop config of one replicate of an arm: the profile, the ablation's `overrides`, then the
    arm's own changes."""
    return loop_config(profile, {**(overrides or {}), **arm_overrides(arm, profile, base, rounds, prefix, replicate)})


def round_counts(client, experiment: str, variant: str, retries: int = 0) -> dict[str, Any]:
    """An arm's rounds so far: `promoted`, `rejected` (candidates the gate turned down) and
    `gave_up` (a round rejected `retries` + 1 times; only with `retries` > 0)."""
    exp = client.get_experiment_by_name(experiment)
    runs = client.search_runs([exp.experiment_id], f"tags.`secl.kind` = 'round' and tags.`secl.variant` = '{variant}'")
    status = [(r.data.tags.get("secl.status"), int(r.data.tags.get("secl.attempt", "0"))) for r in runs]
    return {"promoted": sum(s == "finished" for s, _ in status), "rejected": sum(s == "rejected" for s, _ in status),
            "gave_up": any(runs_.gave_up(s, a, retries) for s, a in status)}


def rounds_left(client, experiment: str, variant: str, rounds: int, retries: int = 0) -> int:
    """What a resumed run still has to run of an arm's `rounds`: with `retries` 0 rounds that ended
    (finished or rejected) count; with retries, promoted ones, and a round given up ends the arm."""
    c = round_counts(client, experiment, variant, retries)
    if retries == 0:
        return max(rounds - c["promoted"] - c["rejected"], 0)
    return 0 if c["gave_up"] else max(rounds - c["promoted"], 0)


def round0_groups(client, w_base, grid: list[str], tau_low: float, tau_high: float,
                  mastered: float) -> tuple[list[str], list[str]]:
    """(boundary, mastered): W_base's round-0 groups, from the measurement pretraining logged with
    it (its matrix row 0: `eval_episodes` starts per setting on the dev block): the settings of
    `grid` inside the band [tau_low, tau_high], and those at SR >= `mastered` outside it. One
    measurement of one model, so every arm and replicate is grouped alike (not by an arm's first
    selection, a sequential test on its own fresh starts), and the block the final evaluation reads
    (the sealed test block) groups nothing."""
    if "matrix_run_id" not in w_base.tags:
        raise tracking.TrackingError(f"tracking.model_name: '{w_base.name}' v{w_base.version} has no round-0 "
                                     f"measurement (tag matrix_run_id); rerun the pretrain flow")
    matrix, _ = tracking.load_matrix(client, w_base.tags["matrix_run_id"])
    if 0 not in matrix.index:
        raise tracking.TrackingError(f"'{w_base.name}' v{w_base.version}: its matrix has no round 0 row")
    row = matrix.loc[0].dropna()
    boundary = [s for s in grid if s in row.index and in_band(row[s], tau_low, tau_high)]
    return boundary, [s for s in grid if s in row.index and row[s] >= mastered and s not in boundary]


def judge_arms(results: dict[str, list], names: list[str], boundary: list[str], mastered: list[str],
               minutes: dict[str, float], counts: dict[str, dict] | None = None) -> dict[str, dict]:
    """Each deployed model's final evaluation (an arm's replicate, `replicate_name`) paired with
    W_base's: pooled change on the round-0 boundary and on the settings W_base had mastered, with
    the rounds behind it (`round_counts`)."""
    from sentinel import verdict

    table = {}
    for name in names:
        t = verdict.verdict_table(verdict.pair(results["W_base"], results[name]),
                                  {"boundary": boundary, "mastered": mastered})
        table[name] = verdict.gain_and_drop(t) | {"minutes": minutes.get(name, 0.0)} | (counts or {}).get(name, {})
    return table


def replicate_counts(arms: list[str], replicates: int, control_replicates: int | None = None) -> dict[str, int]:
    """Replicates per arm: the first arm (the one under test) `replicates`, every other learning arm
    `control_replicates` (default: as many), an arm without rounds of its own (`NO_ROUNDS`) 1."""
    return {a: 1 if a in NO_ROUNDS else replicates if i == 0 or control_replicates is None else control_replicates
            for i, a in enumerate(arms)}


def _count(replicates: int | dict[str, int], arm: str) -> int:
    return 1 if arm in NO_ROUNDS else replicates[arm] if isinstance(replicates, dict) else replicates


def pool_replicates(results: dict[str, list], arms: list[str], replicates: int | dict[str, int], boundary: list[str],
                    mastered: list[str]) -> dict[str, dict]:
    """Per arm with several replicates: the mean change over its replicates on the boundary and the
    mastered settings, each with the hierarchical interval (`verdict.replicate_interval`)."""
    from sentinel import verdict

    out: dict[str, dict] = {}
    for arm in arms:
        names = [replicate_name(arm, r) for r in range(_count(replicates, arm))]
        row: dict[str, Any] = {"replicates": len(names)}
        for scope, settings in (("boundary", boundary), ("mastered", mastered)):
            if settings:
                row[scope] = verdict.replicate_interval([verdict.pair(results["W_base"], results[n], settings)
                                                         for n in names])
        out[arm] = row
    return out


def match_temperature(executor, w_base: str, reference: str, settings: list, boundary: list[str],
                      budget: dict[str, int], rollout, cache: Path | None = None,
                      temperatures: tuple[float, ...] = SHARPEN_TEMPERATURES) -> dict[str, Any]:
    """The sharpening control's temperature, chosen on the dev block only: W_base at each of
    `temperatures` and the `reference` model (a learning arm's final one) at 1, on the round-0
    boundary settings' dev seeds; the temperature whose pooled SR comes closest to the
    reference's. {"temperature", "reference_sr", "sr": {T: pooled SR}}."""
    dev = [s for s in settings if s.name in boundary]
    if not dev:
        raise ValueError("ablation 'sharpen': the round-0 boundary is empty; there is no gain to match")
    off = seeds.block("dev").offset(0, max(budget[s.name] for s in dev))

    def pooled_sr(ckpt: str, t: float) -> float:
        res = measure_budget(executor, ckpt, dev, budget, rollout, seed_offset=off, cache=cache, temperature=t)
        return sum(r.successes for r in res) / sum(r.episodes for r in res)

    ref = pooled_sr(reference, 1.0)
    sr = {t: pooled_sr(w_base, t) for t in temperatures}
    best = min(temperatures, key=lambda t: (abs(sr[t] - ref), -t))
    print(f"sharpen: dev boundary SR of the reference {ref:.3f}; W_base at " +
          ", ".join(f"T={t}: {v:.3f}" for t, v in sr.items()) + f" -> T = {best}", flush=True)
    return {"temperature": best, "reference_sr": ref, "sr": sr}


def recollect_aa(results: dict[str, list], arms: list[str], replicates: int | dict[str, int], boundary: list[str],
                 mastered: list[str]) -> list[dict]:
    """The re-collect A/A, the noise floor of a learning round: per arm with several replicates, each
    pair of its replicates (the same algorithm from the same W_base, collected and trained again on
    other seeds) against each other on the same final seeds, paired, on the boundary and the
    mastered settings (`verdict.compare`). The `none` arm is the simulator's A/A beside it."""
    from itertools import combinations

    from sentinel import verdict

    rows = []
    for arm in arms:
        names = [replicate_name(arm, r) for r in range(_count(replicates, arm))]  # one (no A/A) for NO_ROUNDS
        for a, b in combinations(names, 2):
            for scope, settings in (("boundary", boundary), ("mastered", mastered)):
                if settings:
                    v = verdict.compare(verdict.pair(results[a], results[b], settings), scope)
                    rows.append({"arm": arm, "a": a, "b": b} | v.as_dict())
    return rows


def log_ablation(client, experiment: str, arms: list[str], names: dict[str, str], boundary: list[str],
                 mastered: list[str], table: dict, rounds: int, source: str, final: str = "dev",
                 results: dict[str, list] | None = None, pooled: dict[str, dict] | None = None,
                 replicates: int = 1, retries: int = 0, aa: list[dict] | None = None,
                 digest: str = "") -> tuple[pd.DataFrame, str]:
    """An `ablation` run in the experiment: Table 4 (rounds x arms against W_base, paired;
    reports/table4.py) as the MLflow table `ablation/table4.json`, the final evaluation per deployed
    model as `ablation/final.json`, its every episode (seed and seed namespace) as
    `ablation/episodes.json`, the replicate means as `ablation/replicates.json`, the re-collect A/A
    (replicate against replicate, `recollect_aa`) as `ablation/recollect_aa.json`, metrics
    `<name>/boundary_gain`, `<name>/mastered_drop`; param `final` names the seed block, `config_digest`
    the loop config's (`reports.results.config_digest`). Returns Table 4 and the run's id."""
    import pandas as pd

    from reports import gather, table4
    from sentinel import codeversion, roundlog, verdict

    lineages = [lin for lin in gather.gather(client, experiment, videos=False).lineages
                if lin.model_name in set(names.values())]
    t4 = table4.against_round0(lineages, boundary0=boundary, mastered0=mastered)
    exp = client.get_experiment_by_name(experiment).experiment_id
    run = client.create_run(exp, run_name=f"ablation-{'-'.join(arms)}-{rounds}r", tags={
        "secl.kind": "ablation", "mlflow.note.content": f"ablation: arms {arms}, {rounds} round(s) from {source}; "
        f"Table 4 in ablation/table4.json", **codeversion.run_tags()})
    rid = run.info.run_id
    params = {"arms": ",".join(arms), "rounds": rounds, "checkpoint": source, "boundary0": ",".join(boundary),
              "mastered0": ",".join(mastered),
              "final": final, "replicates": replicates, "retries": retries, "config_digest": digest}
    for k, v in params.items():
        client.log_param(rid, k, str(v))
    client.log_table(rid, data=t4, artifact_file="ablation/table4.json")
    final_rows = [{"arm": a, "block": final, **{k: (v if not isinstance(v, list) else str(v)) for k, v in r.items()}}
                  for a, r in table.items()]
    client.log_table(rid, data=pd.DataFrame(final_rows), artifact_file="ablation/final.json")
    if results:
        client.log_table(rid, data=pd.concat([verdict.outcomes_table(res, name) for name, res in results.items()],
                                             ignore_index=True), artifact_file="ablation/episodes.json")
    if pooled:
        rows = [{"arm": arm, "scope": scope, "block": final, **{k: (str(v) if isinstance(v, list) else v)
                                                                 for k, v in row[scope].items()}}
                for arm, row in pooled.items() for scope in ("boundary", "mastered") if scope in row]
        client.log_table(rid, data=pd.DataFrame(rows), artifact_file="ablation/replicates.json")
    if aa:
        client.log_table(rid, data=pd.DataFrame(aa), artifact_file="ablation/recollect_aa.json")
    roundlog.log_step_metrics(client, rid, {f"{a}/{k}": r[k] for a, r in table.items()
                                            for k in ("boundary_gain", "mastered_drop", "minutes")
                                            if r.get(k) is not None}, rounds)
    client.set_terminated(rid, "FINISHED")
    return t4, rid


@flow(name="ablation", log_prints=True)
def ablation(arms: list[str] = DEFAULT_ARMS, rounds: int = 3,
             profile: Literal["default", "smoke", "frontier"] = "default", overrides: dict[str, Any] | None = None,
             prefix: str | None = None, workers: int = 2,
             replicates: int = 1, final: Literal["dev", "confirm", "test"] = "dev", retries: int = 2,
             control_replicates: int | None = None) -> dict:
    """Run `rounds` rounds of every replicate of every arm (resuming), then the paired final
    evaluation on the `final` seed block (dev, confirm, or the sealed test block: `envs.seeds`) and Table 4.
    `overrides` (dotted keys) change the profile for every arm; each arm's own changes come on top
    (`ARM_CHANGES`); replicate k > 0 of an arm is the lineage `<prefix>-<arm>-r<k>`. Arms compare at
    equal learning rounds: each runs until `rounds` rounds are promoted, a rejected round retried up
    to `retries` times on fresh collection seeds (`LoopConfig.retries`; 0: rejected rounds count).
    The first arm runs `replicates` replicates, the other learning arms `control_replicates`
    (default: as many)."""
    from flows.secl import secl

    check_arms(arms, rounds, replicates, final, retries, control_replicates)
    reps = replicate_counts(arms, replicates, control_replicates)
    t0 = time.perf_counter()
    overrides = dict(overrides or {})
    loop = loop_config(profile, overrides)
    base = loop.tracking
    which = {replicate_name(a, r): (a, r) for a in arms if a not in NO_ROUNDS for r in range(reps[a])}
    configs = {name: arm_config(a, profile, base, rounds, prefix, overrides, r)
               for name, (a, r) in which.items()}  # bad config fails here
    settings = grid_settings(load_grid(loop.grid), loop.eval_episodes)
    client = tracking.connect(base)
    w_base = tracking.round0_version(client, base.model_name)  # not whatever is deployed now
    if w_base is None:
        raise tracking.TrackingError(f"tracking.model_name: '{base.model_name}' has no round-0 version (run the "
                                     f"pretrain flow first)")
    minutes: dict[str, float] = {}
    counts: dict[str, dict] = {}
    for name, (arm, r) in which.items():
        left = rounds_left(client, base.experiment, name, rounds, retries)
        t_arm = time.perf_counter()
        if left > 0:
            secl(profile=profile, overrides={**overrides, **arm_overrides(arm, profile, base, left, prefix, r),
                                             "retries": retries})
        minutes[name] = round((time.perf_counter() - t_arm) / 60, 1)
        counts[name] = round_counts(client, base.experiment, name, retries)
        print(f"{name}: {counts[name]['promoted']} round(s) promoted, {counts[name]['rejected']} candidate(s) "
              f"rejected{' (gave up a round)' if counts[name]['gave_up'] else ''} ({minutes[name]} min this run)",
              flush=True)

    ref = next(iter(configs), None)
    boundary, mastered = round0_groups(client, w_base, [s.name for s in settings], loop.secl.tau_low,
                                       loop.secl.tau_high, loop.gate.mastered)
    ckpts = {"W_base": str(tracking.download_checkpoint(client, w_base))}
    for name, cfg in configs.items():
        mv = client.get_model_version_by_alias(cfg.tracking.model_name, cfg.tracking.alias)
        ckpts[name] = str(tracking.download_checkpoint(client, mv))
    budget = {s.name: max(loop.verdict.boundary_episodes, s.episodes) if s.name in boundary else s.episodes
              for s in settings}
    offset = seeds.block(final).offset(0, max(budget.values()))
    cache = Path(loop.work_dir) / "ablation-final"
    results: dict[str, list] = {}
    with ProcessPoolExecutor(workers, mp_context=get_context("spawn")) as pool:
        executor = Pool(pool)
        for name, ck in ckpts.items():
            print(f"final evaluation on the {final} block: {name} ({sum(budget.values())} episodes)", flush=True)
            results[name] = measure_budget(executor, ck, settings, budget, loop.rollout, seed_offset=offset,
                                           cache=cache)
        if "none" in arms:
            results["none"] = measure_budget(executor, ckpts["W_base"], settings, budget, loop.rollout,
                                             seed_offset=offset, cache=cache, repeat=1)
        if "sharpen" in arms:
            sharpen = match_temperature(executor, ckpts["W_base"], ckpts[ref], settings, boundary, budget,
                                        loop.rollout, cache)
            print(f"sharpen: W_base at T = {sharpen['temperature']} on the {final} block", flush=True)
            results["sharpen"] = measure_budget(executor, ckpts["W_base"], settings, budget, loop.rollout,
                                                seed_offset=offset, cache=cache, temperature=sharpen["temperature"])
            counts["sharpen"] = {"temperature": sharpen["temperature"]}
    names = [*configs, *(a for a in NO_ROUNDS if a in arms)]
    table = judge_arms(results, names, boundary, mastered, minutes, counts)
    pooled = pool_replicates(results, arms, reps, boundary, mastered)
    print(f"final block: {final}; round-0 boundary: {boundary}; mastered: {mastered}")
    print(f"{'model':14s} {'boundary gain':>14s} {'95% CI':>18s} {'mastered drop':>14s} {'minutes':>8s} "
          f"{'promoted':>8s} {'rejected':>8s}")
    for name, r in table.items():
        ci = r["boundary_ci"] or [float("nan")] * 2
        print(f"{name:14s} {r['boundary_gain'] or 0:+14.3f} [{ci[0]:+.3f}, {ci[1]:+.3f}] "
              f"{r['mastered_drop'] or 0:+14.3f} {r['minutes']:8.1f} {r.get('promoted', 0):8d} "
              f"{r.get('rejected', 0):8d}{'  gave up a round' if r.get('gave_up') else ''}")
    if replicates > 1:
        print("mean over replicates, hierarchical 95% interval (replicates, then pairs within settings):")
        for arm, row in pooled.items():
            b = row.get("boundary")
            if b:
                print(f"{arm:14s} {b['diff']:+14.3f} [{b['ci_low']:+.3f}, {b['ci_high']:+.3f}]  "
                      f"{row['replicates']} replicate(s): {', '.join(f'{d:+.3f}' for d in b['per_replicate'])}")
    aa = recollect_aa(results, arms, reps, boundary, mastered)
    if aa:
        print("re-collect A/A (replicate against replicate of the same arm, paired on the same seeds; the noise "
              "floor of a learning round):")
        for row in aa:
            print(f"  {row['b']:>14s} vs {row['a']:<14s} {row['scope']:9s} {row['diff']:+.3f} "
                  f"[{row['ci_low']:+.3f}, {row['ci_high']:+.3f}] ({row['gained']} gained, {row['lost']} lost "
                  f"of {row['n']} pairs)")
    lineages = {n: c.tracking.model_name for n, c in configs.items()}
    digest = config_digest(loop)
    t4, run_id = log_ablation(client, base.experiment, arms, lineages, boundary, mastered, table, rounds,
                      f"{w_base.name} v{w_base.version}", final=final, results=results, pooled=pooled,
                      replicates=replicates, retries=retries, aa=aa, digest=digest)
    print("Table 4 (each deployed round against W_base, paired, from the logged per-episode outcomes):")
    if len(t4):
        print(t4[["variant", "round", "scope", "n", "sr_round0", "sr", "diff", "ci_low", "ci_high", "p_value"]]
              .round(3).to_string(index=False))
    main_arm, main_pooled = table[names[0]], pooled.get(arms[0], {}).get("boundary")
    return {"boundary_gain": main_arm["boundary_gain"],
            "boundary_gain_ci_low": main_arm["boundary_ci"] and main_arm["boundary_ci"][0],
            "mastered_drop": main_arm["mastered_drop"],
            "control_gain": table["control"]["boundary_gain"] if "control" in table else None,
            "replicate_gain": main_pooled and main_pooled["diff"],
            "replicate_gain_ci": main_pooled and [main_pooled["ci_low"], main_pooled["ci_high"]],
            "arm_names": arms, "arms": table, "pooled": pooled, "recollect_aa": aa, "boundary": boundary,
            "mastered": mastered,
            "rounds": rounds, "replicates": replicates, "replicate_counts": reps, "final": final, "retries": retries,
            "ablation_run_id": run_id, "config_digest": digest, "minutes": round((time.perf_counter() - t0) / 60, 1)}
