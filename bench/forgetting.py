"""Forgetting, confirmed: every setting a lineage mastered at some round, that round's model
against the lineage's last, paired on fresh seeds.

    python -m bench.forgetting --work DIR [--lineage bench-default] [--experiment bench-secl]
                               [--profile default] [--set KEY=VALUE ...] [--episodes 60]
                               [--margin 0.10] [--workers 2] [--trace] [--write PAGE.md]

`--work` is a `bench.secl` store (its `mlflow.db`). From the lineage's success-rate matrix (each
round's model on the dev seeds) it takes every setting whose measured SR reached `gate.mastered`
at some round and the round where it was highest (`sentinel.forgetting.best_rounds`). The matrix's
own drop (best minus last) picks the best of up to a dozen noisy 30-episode measures and tests it
on the same seeds, so it is biased towards forgetting. Here the best round's model and the last
model run `--episodes` starts of each such setting from the `confirm` seed namespace
(`envs/seeds.py`: read by nothing that decides anything), on identical starts, and each setting
gets a paired verdict (`sentinel.verdict`): the change, its 95% interval, McNemar's p and its
Holm adjustment over the settings tested. Its class at `--margin`
(`sentinel.forgetting.forgetting_class`): kept (a loss of `margin` ruled out), forgot (a loss
above `margin` whose interval excludes 0) or undecided. A setting whose best round is the last
has nothing to forget and is listed without episodes. `--trace` also runs every round's model on
the same starts of each setting not kept: when the loss happened.

The rollout is the profile's with `--set` on top; where it differs from the rollout the lineage
logged (e.g. a run made before a default changed) the differences are printed and kept in the
JSON, and `--set` makes them agree. Evaluations are cached in the store (its directory
`work/forgetting-confirm`), so a rerun simulates nothing it has run. The verdicts are
logged to the store's experiment as a run (`secl.kind = forgetting`, table
`forgetting/confirm.json`, the episodes in `forgetting/episodes.json`). Last line: JSON with
`settings` (one row per setting), `worst_drop`, `kept` / `forgot` / `undecided` counts,
`criterion_met` (no setting's estimate below -margin), `rollout_differs` and `minutes`.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import pandas as pd

from bench import store

COLUMNS = ["setting", "best_round", "last_round", "sr_best_logged", "sr_last_logged", "n", "sr_best", "sr_last",
           "diff", "ci_low", "ci_high", "gained", "lost", "p_value", "p_holm", "class"]


def holm(p: list[float]) -> list[float]:
    """Holm's step-down adjustment of `p` (same order), capped at 1."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    out, running = [0.0] * len(p), 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        out[i] = running
    return out


def rollout_differences(logged: dict[str, str], rollout) -> dict[str, list[str]]:
    """`rollout.*` params a lineage logged that differ from `rollout` (a RolloutConfig): key ->
    [logged, now]. Keys the lineage did not log (fields added since) are not differences."""
    from sentinel.tracking import flat_params

    now = flat_params(rollout, "rollout.")
    return {k: [logged[k], v] for k, v in now.items() if k in logged and logged[k] != v}


def confirm(best: pd.DataFrame, ckpts: dict[int, str], settings: dict, executor, rollout, episodes: int,
            margin: float, cache: Path | None) -> tuple[pd.DataFrame, pd.DataFrame]:
    """Run the paired confirmation: every setting of `best` (from `best_rounds`) whose best round is
    not the last, on `episodes` starts of the confirm namespace, its best round's model against the
    last round's. `ckpts`: round -> checkpoint directory. Returns (verdicts in `COLUMNS`, one row
    per setting of `best`; the episodes, one row per episode and model)."""
    from envs import seeds
    from sentinel import forgetting, verdict
    from sentinel.secl.measure import measure_budget

    last = max(ckpts)
    offset = seeds.CONFIRM.offset(0, episodes)
    todo = best[best.best_round < last]
    results: dict[int, dict] = {}
    for rnd in sorted({*todo.best_round.tolist(), last} if len(todo) else []):
        names = todo.setting.tolist() if rnd == last else todo[todo.best_round == rnd].setting.tolist()
        print(f"confirm: round {rnd}'s model on {len(names)} setting(s) x {episodes} episodes", flush=True)
        got = measure_budget(executor, ckpts[rnd], [settings[n] for n in names], {n: episodes for n in names},
                             rollout, seed_offset=offset, cache=cache)
        results[rnd] = {r.setting: r for r in got}
    rows, tables = [], []
    for r in best.itertuples(index=False):
        row = {"setting": r.setting, "best_round": r.best_round, "last_round": last,
               "sr_best_logged": r.sr_best, "sr_last_logged": r.sr_last}
        if r.best_round < last:
            b, a = results[r.best_round][r.setting], results[last][r.setting]
            v = verdict.compare(verdict.pair([b], [a]), r.setting)
            row |= {"n": v.n, "sr_best": v.sr_before, "sr_last": v.sr_after, "diff": v.diff, "ci_low": v.ci_low,
                    "ci_high": v.ci_high, "gained": v.gained, "lost": v.lost, "p_value": v.p_value,
                    "class": forgetting.forgetting_class(v.diff, v.ci_low, v.ci_high, margin)}
            tables += [verdict.outcomes_table([b], f"round {r.best_round}"),
                       verdict.outcomes_table([a], f"round {last}")]
        else:
            row |= {"n": 0, "class": "best at last round"}
        rows.append(row)
    table = pd.DataFrame(rows, columns=COLUMNS)
    tested = table["n"] > 0
    if tested.any():
        table.loc[tested, "p_holm"] = holm(table.loc[tested, "p_value"].tolist())
    episodes_ = pd.concat(tables, ignore_index=True) if tables else pd.DataFrame()
    return table, episodes_


def trace(names: list[str], ckpts: dict[int, str], settings: dict, executor, rollout, episodes: int,
          cache: Path | None) -> pd.DataFrame:
    """SR of every round's model (`ckpts`: round -> checkpoint) in each setting of `names`, on the
    same confirm starts as `confirm`: when a loss happened. Index: round; columns: settings."""
    from envs import seeds
    from sentinel.secl.measure import measure_budget

    offset = seeds.CONFIRM.offset(0, episodes)
    rows = {}
    for rnd, ckpt in sorted(ckpts.items()):
        print(f"trace: round {rnd}'s model on {len(names)} setting(s) x {episodes} episodes", flush=True)
        got = measure_budget(executor, ckpt, [settings[n] for n in names], {n: episodes for n in names}, rollout,
                             seed_offset=offset, cache=cache)
        rows[rnd] = {r.setting: r.sr for r in got}
    out = pd.DataFrame.from_dict(rows, orient="index")[names]
    out.index.name = "round"
    return out


def summary(table: pd.DataFrame, margin: float) -> dict:
    tested = table[table["n"] > 0]
    counts = tested["class"].value_counts()
    return {"tested": len(tested), "worst_drop": float(-tested["diff"].min()) if len(tested) else 0.0,
            "kept": int(counts.get("kept", 0)), "forgot": int(counts.get("forgot", 0)),
            "undecided": int(counts.get("undecided", 0)), "best_at_last": int((table["n"] == 0).sum()),
            "criterion_met": bool((tested["diff"] >= -margin).all()), "margin": margin}


def markdown_table(table: pd.DataFrame) -> str:
    from reports.results import markdown

    def f(v, signed=False):
        return "" if pd.isna(v) else (f"{v:+.3f}" if signed else f"{v:.3f}")

    rows = [[r.setting, str(r.best_round), f(r.sr_best_logged), f(r.sr_last_logged),
             str(int(r.n)) if r.n else "", f(r.sr_best), f(r.sr_last), f(r.diff, True),
             "" if not r.n else f"[{r.ci_low:+.3f}, {r.ci_high:+.3f}]", f"{r.gained:.0f} / {r.lost:.0f}" if r.n else "",
             "" if pd.isna(r.p_holm) else f"{r.p_holm:.3g}", r[-1]]  # r[-1]: "class", a keyword
            for r in table.itertuples(index=False)]
    return markdown(["setting", "best round", "SR best (dev)", "SR last (dev)", "pairs (confirm)", "SR best",
                     "SR last", "change", "95% CI", "gained / lost", "Holm p", "class"], rows)


def page(out: dict, table: pd.DataFrame, prov: dict[str, str], traced: pd.DataFrame | None = None) -> str:
    lines = [f"# Forgetting, confirmed on fresh seeds: lineage `{out['lineage']}`", "",
             "Every setting the lineage measured at or above `gate.mastered` "
             f"({out['mastered']}) at some round: the round where its dev SR was highest, that round's model "
             f"against the last round's ({out['last_round']}), paired on {out['episodes']} starts of the `confirm` "
             "seed namespace, which no decision reads. Columns 3 and 4 are the lineage's own matrix "
             "(dev seeds; the best of many measures, so biased towards forgetting); the rest is the "
             f"confirmation. Class at margin {out['margin']}: kept = a loss of the margin ruled out; forgot = a loss "
             "above the margin whose interval excludes 0; undecided = neither.", "",
             markdown_table(table), "",
             f"Tested {out['tested']} setting(s): {out['kept']} kept, {out['forgot']} forgot, {out['undecided']} "
             f"undecided; {out['best_at_last']} at their best in the last round. Largest estimated loss "
             f"{out['worst_drop']:.3f}; no estimate below -{out['margin']}: "
             f"{'yes' if out['criterion_met'] else 'no'}.", ""]
    if traced is not None:
        from reports.results import markdown

        lines += [f"SR of every round's model on the same {out['episodes']} confirm starts, in the settings not kept "
                  "(`--trace`):", "",
                  markdown(["round", *traced.columns], [[str(r), *(f"{v:.3f}" for v in row)]
                                                        for r, row in zip(traced.index, traced.to_numpy())]), ""]
    if out["rollout_differs"]:
        lines += ["Rollout fields that differ from what the lineage logged (logged -> used): " + ", ".join(
            f"`{k}` {a} -> {b}" for k, (a, b) in out["rollout_differs"].items()) + ".", ""]
    lines += ["## Provenance", "", *(f"- {k}: {v}" for k, v in prov.items()), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    from envs import seeds
    from sentinel import overrides as ov
    from sentinel.config import profile_names

    ap = argparse.ArgumentParser(prog="python -m bench.forgetting", description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="a bench.secl store (the directory holding mlflow.db)")
    ap.add_argument("--lineage", default="bench-default", help="registered model name of the lineage")
    ap.add_argument("--experiment", default="bench-secl")
    ov.add_arguments(ap, profile_names())
    ap.add_argument("--episodes", type=int, default=60, help="confirm starts per setting")
    ap.add_argument("--margin", type=float, default=0.10, help="forgetting margin (SR points as a fraction)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--trace", action="store_true",
                    help="also run every round's model on the settings not kept (when did the loss happen?)")
    ap.add_argument("--write", default=None, metavar="PAGE.md", help="write the table and its provenance as a page")
    args = ap.parse_args(argv)
    work = Path(args.work).resolve()
    try:
        from sentinel.config import loop_config

        loop = loop_config(args.profile, args.overrides)
        if not 1 <= args.episodes <= seeds.MAX_EPISODES:
            raise ValueError(f"--episodes must be in [1, {seeds.MAX_EPISODES}], got {args.episodes}")
        if not 0 < args.margin < 1:
            raise ValueError(f"--margin must be in (0, 1), got {args.margin}")
        if args.workers < 1:
            raise ValueError(f"--workers must be at least 1, got {args.workers}")
        client = store.open_store(work)
    except ValueError as e:
        ap.error(str(e))
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    from envs.frontier import replay
    from envs.settings import load_grid
    from sentinel import forgetting, tracking
    from sentinel.secl.executor import Pool
    from sentinel.secl.measure import grid_settings

    t0 = time.perf_counter()
    try:
        exp_id, lin, versions = store.read_lineage(client, args.experiment, args.lineage)
    except ValueError as e:
        ap.error(str(e))
    if lin.matrix.empty or not versions:
        ap.error(f"--lineage: '{args.lineage}' has no deployed version with a matrix")
    last = max(versions)
    logged = client.get_run(versions[last].tags["matrix_run_id"]).data.params
    differs = rollout_differences(logged, loop.rollout)
    for k, (a, b) in differs.items():
        print(f"note: {k} is {b} here but the lineage logged {a} (pass --set {k}=... to match it)", flush=True)
    settings = {s.name: s for s in replay(grid_settings(load_grid(loop.grid), None), lin.tree)}
    best = forgetting.best_rounds(lin.matrix.loc[lin.matrix.index <= last], loop.gate.mastered)
    missing = sorted(set(best.setting) - set(settings))
    if missing:
        ap.error(f"settings {missing} are in the lineage's matrix but not in grid '{loop.grid}' or its family tree "
                 f"(pass the profile the lineage ran with)")
    need = sorted(versions) if args.trace else sorted({*best.best_round.tolist(), last})
    ckpts = {r: str(tracking.download_checkpoint(client, versions[r])) for r in need if r in versions}
    absent = [r for r in need if r not in ckpts]
    if absent:
        ap.error(f"rounds {absent} of '{args.lineage}' have no registered version to evaluate")
    cache = work / "work" / "forgetting-confirm"
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        table, episodes = confirm(best, ckpts, settings, Pool(pool), loop.rollout, args.episodes, args.margin,
                                  cache)
        traced = None
        flagged = table[(table["n"] > 0) & (table["class"] != "kept")].setting.tolist()
        if args.trace and flagged:
            traced = trace(flagged, ckpts, settings, Pool(pool), loop.rollout, args.episodes,
                           cache)
    minutes = round((time.perf_counter() - t0) / 60, 1)
    out = {"lineage": args.lineage, "last_round": last, "mastered": loop.gate.mastered, "episodes": args.episodes,
           "seed_namespace": "confirm", **summary(table, args.margin), "rollout_differs": differs,
           "trace": None if traced is None else {str(k): v for k, v in traced.round(4).to_dict().items()},
           "minutes": minutes}
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(table.drop(columns=["p_value"]).round(3).to_string(index=False))
        if traced is not None:
            print("SR on the confirm starts, by round (settings not kept):")
            print(traced.round(3).to_string())
    run = client.create_run(exp_id, run_name=f"forgetting-{args.lineage}",
                            tags={"secl.kind": "forgetting", "secl.model_name": args.lineage})
    try:
        client.log_table(run.info.run_id, data=table, artifact_file="forgetting/confirm.json")
        if len(episodes):
            client.log_table(run.info.run_id, data=episodes, artifact_file="forgetting/episodes.json")
        for k in ("tested", "worst_drop", "kept", "forgot", "undecided"):
            client.log_metric(run.info.run_id, f"forgetting/{k}", float(out[k]))
        client.log_param(run.info.run_id, "episodes", args.episodes)
        client.log_param(run.info.run_id, "margin", args.margin)
        client.set_terminated(run.info.run_id)
    except Exception:
        client.set_terminated(run.info.run_id, "FAILED")
        raise
    out["run_id"] = run.info.run_id
    if args.write:
        from reports import results

        command = results.command_line("python -m bench.forgetting", sys.argv[1:] if argv is None else argv)
        prov = results.provenance(command, work, results.config_digest(loop), minutes)
        dest = Path(args.write)
        dest.parent.mkdir(parents=True, exist_ok=True)
        dest.write_text(page(out, table, prov, traced))
        print(f"page: {dest}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
