"""The flow's round logger (`sentinel.secl.log.RoundLog`): what each stage produced, on the round's
MLflow run (the candidate's SR and round metrics on the parent run too) and in the flow log.

Metric names are `<stage>/<name>[/<setting>]` (sentinel/roundlog.py); artifacts: `thoughts/`,
`dataset/` (and the run's dataset input), `adapters/`, the candidate's logged model,
`evaluation/` (before_after, episodes, verdict, the unfused online policy and its episodes), `videos/`. The
outcome the flow returns (seconds, boundary, collect, before_after, verdict) goes into `rnd.info`.
It lives in flows/, not sentinel/: it reads the round's run and the lineage's matrix, and uses
reports/ (forgetting, the before / after table), which sentinel/ does not import for a round.
"""
from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
from mlflow.tracking import MlflowClient

from flows import videos
from flows.registry import Deployed
from flows.runs import Round
from reports import summary
from sentinel import forgetting, lineagelog, roundlog, tracking
from sentinel import verdict as verdict_
from sentinel.config import LoopConfig
from sentinel.secl.collect import Dataset, episodes_table, features
from sentinel.secl.measure import describe

POOLED = ("diff", "ci_low", "ci_high", "p_value", "n", "discordance", "sr_before", "sr_after")


class MlflowRoundLog:
    def __init__(self, client: MlflowClient, rnd: Round, deployed: Deployed, cfg: LoopConfig):
        self.client, self.rnd, self.deployed, self.cfg = client, rnd, deployed, cfg
        self.run_id, self.step = rnd.run_id, rnd.round
        self.matrix: pd.DataFrame | None = None  # the deployed matrix with this round's row, once evaluated
        rnd.info.setdefault("seconds", {})

    def _metrics(self, values: dict[str, float], model_uri: str | None = None) -> None:
        roundlog.log_step_metrics(self.client, self.run_id, values, self.step, roundlog.model_id(model_uri))

    def stage_seconds(self, stage: str, seconds: float) -> None:
        self.rnd.info["seconds"][stage] = seconds
        self._metrics({f"stage_seconds/{stage}": seconds})

    def scheduled(self, plan) -> None:
        """The settings this round measures (`schedule.rotate`): `schedule/measured`, `schedule/skipped`,
        `schedule/flagged` and `schedule.json` (which were watched, flagged, rotated in, skipped)."""
        self._metrics({"schedule/measured": len(plan.active), "schedule/skipped": len(plan.skipped),
                       "schedule/flagged": len(plan.flagged)})
        self.client.log_dict(self.run_id, plan.as_dict(), "schedule.json")
        self.rnd.info["schedule"] = {"measured": len(plan.active), "skipped": len(plan.skipped)}
        if not plan.full:
            print(f"schedule: measuring {len(plan.active)} of {len(plan.active) + len(plan.skipped)} settings "
                  f"({len(plan.watched)} watched, {len(plan.flagged)} of them flagged; {len(plan.rotated)} rotated "
                  f"in: {', '.join(plan.rotated) or 'none'})")

    def measured(self, before: list) -> None:
        describe(before)
        roundlog.log_results(self.client, [self.run_id], before, step=self.step, prefix="measure/sr")
        roundlog.log_thoughts(self.client, self.run_id, before, self.step, "measure")

    def selection_measured(self, results: list, budget: int) -> None:
        """`select/sr/*`, `select/episodes/*` and the fraction of the fixed budget the SPRT used."""
        describe(results)
        used = sum(r.episodes for r in results)
        roundlog.log_results(self.client, [self.run_id], results, step=self.step, prefix="select/sr")
        self.client.log_table(self.run_id, data=verdict_.outcomes_table(results, f"v{self.deployed.version}"),
                              artifact_file="select/episodes.json")
        self._metrics({f"select/episodes/{r.setting}": r.episodes for r in results}
                      | {"select/episode_fraction": used / budget})
        print(f"sequential selection: {used} of {budget} episodes ({used / budget:.0%} of the fixed budget)")

    def boundary(self, boundary: list[str], tau_low: float, tau_high: float) -> None:
        self.client.set_tag(self.run_id, "secl.boundary", ",".join(boundary) or "(empty)")
        self._metrics({"boundary_size": len(boundary)})
        self.rnd.info["boundary"] = boundary
        print(f"boundary ({tau_low} <= SR <= {tau_high}): {boundary or 'none'}")

    def frontier(self, growth, measured: list) -> None:
        """The frontier stage: the admitted settings' measure (`measure/sr/*`, as the grid's), every
        screened proposal's episodes (`frontier/screened.json`), the admissions (`frontier/admitted.json`:
        the round's part of the grid's family tree), and what was skipped and why. The round's whole grid
        (`grid.yaml`) and the lineage's whole tree (`frontier/tree.json`) are the flow's (`runs.log_grid`)."""
        print(growth.describe())
        roundlog.log_results(self.client, [self.run_id], measured, step=self.step, prefix="measure/sr")
        self._metrics({"frontier/screened": len(growth.screened), "frontier/admitted": len(growth.admitted),
                       "frontier/skipped": len(growth.skipped)})
        if growth.screened:
            screened = verdict_.outcomes_table(growth.screened, f"v{self.deployed.version}")
            self.client.log_table(self.run_id, data=screened, artifact_file="frontier/screened.json")
        self.client.log_dict(self.run_id, {"admitted": [a.as_dict() for a in growth.admissions],
                                           "skipped": [{"name": n, "reason": why} for n, why in growth.skipped]},
                             "frontier/admitted.json")
        self.client.set_tag(self.run_id, "secl.frontier_admitted", ",".join(a.name for a in growth.admissions)
                            or "(none)")
        self.rnd.info["frontier"] = [a.as_dict() for a in growth.admissions]

    def _lineage_run(self) -> str | None:
        exp = self.client.get_run(self.run_id).info.experiment_id
        return lineagelog.find(self.client, exp, self.cfg.tracking.model_name)

    def held_out_measured(self) -> bool:
        """Whether the lineage run already holds a held-out measurement (`held_out/sr`): its baseline."""
        if not self.cfg.frontier.held_out:  # none configured: nothing to ask the tracking server
            return False
        lineage = self._lineage_run()
        return lineage is not None and "held_out/sr" in self.client.get_run(lineage).data.metrics

    def held_out(self, step: int, results: list) -> None:
        """The held-out settings (`frontier.held_out`) of the model after round `step`: `held_out/sr/*`
        and the pooled `held_out/sr` at that step, and their episodes (`held_out/episodes_<step>.json`:
        every measurement on the same evaluation seeds, so rounds pair)."""
        n = sum(r.episodes for r in results)
        pooled = sum(r.successes for r in results) / n if n else float("nan")
        print(f"held-out settings after round {step}: pooled SR {pooled:.3f} over {len(results)} settings, "
              f"{n} episodes")
        values = {f"held_out/sr/{r.setting}": r.sr for r in results} | {"held_out/sr": pooled}
        roundlog.log_step_metrics(self.client, self.run_id, values, step)
        lineage = self._lineage_run()
        if lineage is not None:  # the lineage run's chart: held-out SR over rounds beside sr/<setting>
            roundlog.log_step_metrics(self.client, lineage, values, step)
        self.client.log_table(self.run_id, data=verdict_.outcomes_table(results, f"round {step}"),
                              artifact_file=f"held_out/episodes_{step}.json")

    def collect_block(self, block: int) -> None:
        self.client.log_param(self.run_id, "collect.seed_block", str(block))

    def collected(self, stats: list, dataset: Dataset) -> None:
        """Per-setting collection counts, and the dataset as the run's input and artifact `dataset/`."""
        per_setting: dict[str, float] = {}
        for st in stats:
            per_setting |= {f"collect/kept/{st.setting}": st.kept, f"collect/successes/{st.setting}": st.successes,
                            f"collect/kept_failures/{st.setting}": st.kept_failures,
                            f"collect/relabelled/{st.setting}": st.relabelled,
                            f"collect/branched/{st.setting}": st.branched,
                            f"collect/reasoner_failures/{st.setting}": st.reasoner_failures,
                            f"collect/starts/{st.setting}": st.starts,
                            f"collect/always_success_starts/{st.setting}": st.always_success_starts,
                            f"collect/never_success_starts/{st.setting}": st.never_success_starts}
            if st.varying_start_fraction is not None:
                per_setting[f"collect/varying_start_fraction/{st.setting}"] = st.varying_start_fraction
            vary = "n/a" if st.varying_start_fraction is None else f"{st.varying_start_fraction:.2f}"
            fails = f" and {st.kept_failures} failures (with advantages)" if st.kept_failures else ""
            fails += f" and {st.relabelled} failures relabelled with the goal they reached" if st.relabelled else ""
            fails += f" and {st.branched} successes from points of earlier episodes (reverse curriculum or failure " \
                     "branches)" if st.branched else ""
            fails += f" and {st.reasoner_failures} failures for the reasoner alone (labelled from their states)" \
                if st.reasoner_failures else ""
            own = st.kept - st.kept_failures - st.relabelled - st.branched - st.reasoner_failures
            print(f"  collect {st.setting}: kept {own} of "
                  f"{st.successes} "
                  f"successes{fails} from {st.starts} starts; outcome varies across attempts on {vary} of starts")
        self._metrics(per_setting | {"collect/kept": dataset.episodes})
        self.client.log_table(self.run_id, data=episodes_table(stats),
                              artifact_file="collect/episodes.json")
        self.rnd.info["collect"] = {st.setting: {"kept": st.kept, "varying": st.varying_start_fraction} for st in stats}
        if dataset.episodes == 0:
            return
        rollouts = [r for st in stats for r in st.rollouts]
        digest = tracking.log_dataset(self.client, self.run_id, features(rollouts),
                                      name=f"boundary-successes-round-{self.step}",
                                      source=str(Path(dataset.path).resolve()), digest=dataset.digest)
        self.client.log_artifact(self.run_id, dataset.path, "dataset")
        print(f"dataset: {dataset.episodes} trajectories, {dataset.transitions} transitions, digest {digest}")

    def replayed(self, replayed) -> None:
        """What replay added (`collect/replayed/<setting>`, `collect/replay.json`: counts and source files), and
        the training set (fresh + replayed) as the run's input and artifact `dataset/training_set.npz`."""
        ds = replayed.dataset
        self._metrics({f"collect/replayed/{k}": v for k, v in replayed.per_setting.items()}
                      | {"collect/replayed": sum(replayed.per_setting.values()), "collect/trained_on": ds.episodes})
        self.client.log_dict(self.run_id, {"per_setting": replayed.per_setting,
                                           "sources": {k: Path(v).parent.parent.name for k, v in
                                                       replayed.sources.items()}}, "collect/replay.json")
        self.rnd.info["replayed"] = replayed.per_setting
        if not replayed.per_setting:
            return
        self._training_set(replayed.rollouts, ds, f"training-set-round-{self.step}", "dataset")
        print(f"replay: {sum(replayed.per_setting.values())} trajectories of {len(replayed.per_setting)} earlier "
              f"setting(s) beside the round's own; training set {ds.episodes} trajectories, digest {ds.digest}")

    def rehearsed(self, rehearsed) -> None:
        """What rehearsal added (`rehearse/kept/<setting>`, its attempts as `rehearse/episodes.json`), and
        the training set (boundary + rehearsed) as the run's input and artifact `rehearse/`."""
        ds = rehearsed.dataset
        self._metrics({f"rehearse/kept/{k}": v for k, v in rehearsed.per_setting.items()}
                      | {f"rehearse/episodes/{st.setting}": st.starts for st in rehearsed.stats}
                      | {"rehearse/kept": sum(rehearsed.per_setting.values()), "collect/trained_on": ds.episodes})
        self.client.log_table(self.run_id, data=episodes_table(rehearsed.stats), artifact_file="rehearse/episodes.json")
        self.rnd.info["rehearsed"] = rehearsed.per_setting
        print(f"rehearsal: {sum(rehearsed.per_setting.values())} successes in {len(rehearsed.per_setting)} mastered "
              f"setting(s) beside the boundary's; training set {ds.episodes} trajectories")
        if not rehearsed.rollouts:
            return
        self._training_set(rehearsed.rollouts, ds, f"rehearsed-set-round-{self.step}", "rehearse")

    def _training_set(self, rollouts: list, ds: Dataset, name: str, artifact_dir: str) -> None:
        """A training set other than the boundary's collection: the run's input `name` and an artifact."""
        tracking.log_dataset(self.client, self.run_id, features(rollouts), name=name,
                             source=str(Path(ds.path).resolve()), digest=ds.digest)
        self.client.log_artifact(self.run_id, ds.path, artifact_dir)

    def trained(self, history: list) -> None:
        """A cached adapter (a rerun, or the same data and code in another run): its curves, logged here too."""
        if any(k.startswith("train/") for k in self.client.get_run(self.run_id).data.metrics):
            return  # logged live by the training task
        log = roundlog.train_logger(self.client, self.run_id, "train")
        for step, metrics in history:
            log(metrics, step)
        self.client.set_tag(self.run_id, "secl.train_cached", "true")
        print(f"train: reused the cached adapter of identical inputs ({len(history)} logged points)")

    def online_policy(self, checkpoint: str) -> str:
        """The unfused online model, logged to the round run so that workers on other machines fetch it."""
        self.client.log_artifacts(self.run_id, checkpoint, "evaluation/online_policy")
        return f"runs:/{self.run_id}/evaluation/online_policy"

    def online_measured(self, results: list) -> None:
        describe(results)
        roundlog.log_results(self.client, [self.run_id], results, step=self.step, prefix="online_sr")
        self.client.log_table(self.run_id, data=verdict_.outcomes_table(results, "online"),
                              artifact_file="evaluation/online_episodes.json")

    def fused(self, report: dict, online_dir: str, checkpoint: str) -> str:
        """Both adapters, the fuse report and the candidate as a logged model; its URI."""
        scalars = {f"fuse/{k}": float(v) for k, v in report.items() if isinstance(v, (int, float))}
        self._metrics(scalars)
        self.client.log_dict(self.run_id, json.loads(json.dumps(report, default=str)), "adapters/fuse_report.json")
        self.client.log_artifacts(self.run_id, online_dir, "adapters/online")
        self.client.log_artifacts(self.run_id, str(Path(checkpoint) / "offline"), "adapters/offline")
        model_uri = tracking.log_policy(self.run_id, Path(checkpoint))
        reasoner = "" if self.cfg.secl.reasoner_alpha is None else f", reasoner_alpha={self.cfg.secl.reasoner_alpha}"
        print(f"fuse: {self.cfg.secl.fusion}, alpha={self.cfg.secl.alpha}{reasoner}; "
              + ", ".join(f"{k}={v:.3g}" for k, v in scalars.items()))
        return model_uri

    def evaluated(self, before: list, after: list, boundary: list[str], online: list | None,
                  model_uri: str | None) -> None:
        """The candidate's SR (also on its LoggedModel), its row appended to the deployed matrix,
        forgetting, and the before / after (/ unfused online) table."""
        describe(after)
        mid = roundlog.model_id(model_uri)
        runs = [self.run_id, self.rnd.parent_run_id]
        roundlog.log_results(self.client, runs, after, step=self.step, model_id=mid)
        roundlog.log_thoughts(self.client, self.run_id, after, self.step, "evaluate")
        self.matrix = forgetting.with_row(self.deployed.matrix, self.step, {r.setting: r.sr for r in after})
        roundlog.log_round_metrics(self.client, runs, self.matrix, self.step, model_id=mid)
        table = summary.before_after_table(before, after, boundary, online)
        self.client.log_table(self.run_id, data=table, artifact_file="evaluation/before_after.json")
        self.rnd.info["before_after"] = table.to_dict(orient="records")
        for rec in table.itertuples():
            if rec.boundary:
                unfused = "" if not rec.ci_online_unfused else \
                    f"   (online adapter unfused: {rec.sr_online_unfused:.2f} {rec.ci_online_unfused})"
                print(f"  {rec.setting}: {rec.sr_before:.2f} {rec.ci_before} -> {rec.sr_after:.2f} {rec.ci_after}"
                      f"{unfused}")
        if online:
            kept = summary.fusion_check(online, after)
            self._metrics({f"fusion/vs_online/{k}": float(kept[k]) for k in ("diff", "ci_low", "ci_high", "n",
                                                                             "p_value")}, model_uri)
            self.rnd.info["fusion_vs_online"] = {k: kept[k] for k in ("diff", "ci_low", "ci_high", "p_value", "n")}
            print(f"fusion: the candidate against the unfused online adapter, {kept['n']} paired boundary episodes: "
                  f"{kept['sr_before']:.3f} -> {kept['sr_after']:.3f}, {kept['diff']:+.3f} "
                  f"[{kept['ci_low']:+.3f}, {kept['ci_high']:+.3f}]")

    def videos(self, settings: list, results: list) -> int:
        return videos.log_videos(self.client, self.rnd, self.deployed.version, settings, results)

    def video_error(self, error: Exception) -> None:
        videos.video_error(self.client, self.rnd, error)

    def verdict(self, before: list, after: list, table: pd.DataFrame, pooled: dict, model_uri: str | None) -> None:
        """Both models' per-episode outcomes (`evaluation/episodes.json`), the verdict table
        (`evaluation/verdict.json`) and `verdict/<group>/*`, `verdict/diff/<setting>` metrics."""
        episodes = pd.concat([verdict_.outcomes_table(before, f"v{self.deployed.version}"),
                              verdict_.outcomes_table(after, "candidate")], ignore_index=True)
        self.client.log_table(self.run_id, data=episodes, artifact_file="evaluation/episodes.json")
        self.client.log_table(self.run_id, data=table, artifact_file="evaluation/verdict.json")
        metrics: dict[str, float] = {}
        for row in table.to_dict("records"):
            if row["pooled"]:
                metrics |= {f"verdict/{row['scope']}/{k}": float(row[k]) for k in POOLED}
            else:
                metrics[f"verdict/diff/{row['scope']}"] = float(row["diff"])
        self._metrics(metrics, model_uri)
        for scope in ("boundary", "mastered"):
            if scope in pooled:
                r = pooled[scope]
                print(f"verdict {scope} ({r['settings']} settings, {r['n']} paired episodes): {r['sr_before']:.3f} -> "
                      f"{r['sr_after']:.3f}, {r['diff']:+.3f} [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}], "
                      f"{r['gained']} gained / {r['lost']} lost, McNemar p = {r['p_value']:.3g}")
        self.rnd.info["verdict"] = {k: {f: v[f] for f in ("diff", "ci_low", "ci_high", "p_value", "n", "settings")}
                                    for k, v in pooled.items()}

    def gate(self, promote: bool, reason: str, test: dict | None, families: list | None = None) -> None:
        """The gate's decision: metrics `gate/promote`; for the mastered settings' sequential test
        `gate/pairs`, `gate/llr`, `gate/capped`; per task family (`gate.family_verdicts`, Bonferroni
        intervals) `gate/family/<family>/{diff,ci_low,ci_high,n}`; tag `secl.gate_reason`; the flow log line."""
        metrics = {"gate/promote": float(promote)}
        if test is not None:
            metrics |= {"gate/pairs": float(test["n"]), "gate/llr": float(test["llr"]),
                        "gate/capped": float(test["capped"])}
        for f in families or []:
            metrics |= {f"gate/family/{f['scope']}/{k}": float(f[k]) for k in ("diff", "ci_low", "ci_high", "n")}
        self._metrics(metrics)
        self.client.set_tag(self.run_id, "secl.gate_reason", reason[:5000])
        print(f"gate: {reason}", flush=True)
        self.rnd.info["gate"] = {"promote": promote, "reason": reason, "test": test, "families": families}
