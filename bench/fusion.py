"""What the fusion kept of each round's training: per round of every lineage in a `bench.secl` store, the
boundary SR before the round, of the unfused online model W_deploy + Delta W_online, and of the fused
candidate, all three on the same seeds.

    python -m bench.fusion --work DIR [--experiment bench-secl] [--lineage NAME ...] [--write PAGE.md]

`--work` is a `bench.secl` store (its `mlflow.db`). A round with `evaluate_online` measures the online
model on the first seeds of each boundary setting (its `online_sr/*`), which the deployed model and
the candidate also ran. Rounds that logged the online model's episodes
(`evaluation/online_episodes.json`) get a paired verdict, fused against online (stratified bootstrap
95% interval, exact McNemar), the `fusion/vs_online/*` the round logged; older rounds have only the
online model's per-setting counts, so their difference is on identical seeds but unpaired, without
an interval. `fused - online` < 0: the fusion gave back part of what the round's training learned.
Each lineage (tag `secl.variant`) is pooled over its rounds, rejected attempts included. Reads only
what the store logged; simulates nothing. Last line: JSON with `rounds` and `lineages`.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from bench import store
from reports.gather import read_table

COLUMNS = ["lineage", "round", "status", "settings", "n", "sr_before", "sr_online", "sr_fused", "fused_minus_online",
           "ci_low", "ci_high", "paired"]


def round_pairs(metrics: dict[str, float], episodes: pd.DataFrame, online: pd.DataFrame | None) -> pd.DataFrame:
    """(setting, seed, before, online, fused) on the seeds the online model ran. Without its episodes
    (`online` None), each setting's first `online_sr_episodes` seeds, with the online model's successes
    spread over them as counts only (its column is then the setting's count, not per seed: NaN)."""
    cand = episodes[episodes.model == "candidate"]
    before = episodes[episodes.model != "candidate"]
    if online is not None:
        on = online.rename(columns={"success": "online"})[["setting", "seed", "online"]]
    else:
        names = [k.split("/", 1)[1] for k in metrics if k.startswith("online_sr_episodes/")]
        on = pd.concat([cand[cand.setting == s].sort_values("seed").head(int(metrics[f"online_sr_episodes/{s}"]))
                        [["setting", "seed"]] for s in names], ignore_index=True)
        on["online"] = float("nan")
    key = ["setting", "seed"]
    out = on.merge(cand[[*key, "success"]].rename(columns={"success": "fused"}), on=key)
    out = out.merge(before[[*key, "success"]].rename(columns={"success": "before"}), on=key)
    if len(out) != len(on):
        raise ValueError(f"round_pairs: {len(on) - len(out)} online seeds have no candidate or deployed episode")
    return out.astype({"before": int, "fused": int})


def summarise(lineage: str, label: str, status: str, pairs: pd.DataFrame, online_successes: int | None) -> dict:
    """One row of COLUMNS from a round's (or a pooled lineage's) pairs; `online_successes` when the
    online column holds no per-seed outcomes."""
    from sentinel import verdict

    n = len(pairs)
    paired = online_successes is None
    sr_online = pairs["online"].mean() if paired else online_successes / n
    row = {"lineage": lineage, "round": label, "status": status, "settings": int(pairs["setting"].nunique()), "n": n,
           "sr_before": pairs["before"].mean(), "sr_online": sr_online, "sr_fused": pairs["fused"].mean(),
           "ci_low": None, "ci_high": None, "paired": paired}
    row["fused_minus_online"] = row["sr_fused"] - sr_online
    if paired:
        v = verdict.compare(pd.DataFrame({"setting": pairs["setting"], "before": pairs["online"].astype(int),
                                          "after": pairs["fused"]}), "fusion")
        row |= {"ci_low": v.ci_low, "ci_high": v.ci_high}
    return row


def read(client, experiment: str, lineages: list[str] | None) -> tuple[list[dict], list[dict]]:
    """(a row per round, a row per lineage) of every round in `experiment` that measured its online model."""
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        raise ValueError(f"--experiment: no experiment '{experiment}' in the store")
    runs = [r for r in client.search_runs([exp.experiment_id], "tags.`secl.kind` = 'round'", max_results=50_000)
            if any(k.startswith("online_sr_episodes/") for k in r.data.metrics)]
    found = sorted({r.data.tags.get("secl.variant", "") for r in runs})
    missing = [n for n in lineages or [] if n not in found]
    if missing:
        raise ValueError(f"--lineage: {missing} measured no online model in '{experiment}' (lineages: {found})")
    rounds, pooled = [], []
    with tempfile.TemporaryDirectory() as tmp:
        by: dict[str, list[tuple[pd.DataFrame, int | None]]] = {}
        for r in sorted(runs, key=lambda r: r.info.start_time):
            name, m = r.data.tags.get("secl.variant", ""), r.data.metrics
            if lineages and name not in lineages:
                continue
            episodes = read_table(client, r.info.run_id, "evaluation/episodes.json", tmp)
            if episodes is None:
                continue  # a round that failed before its evaluation
            online = read_table(client, r.info.run_id, "evaluation/online_episodes.json", tmp)
            pairs = round_pairs(m, episodes, online)
            count = None if online is not None else int(sum(
                round(m[f"online_sr/{s}"] * m[f"online_sr_episodes/{s}"]) for s in pairs["setting"].unique()))
            label = r.data.tags.get("mlflow.runName", r.info.run_id)
            rounds.append(summarise(name, label, r.data.tags.get("secl.status", ""), pairs, count))
            by.setdefault(name, []).append((pairs.assign(setting=label + "/" + pairs["setting"]), count))
        for name, parts in by.items():
            counts = [c for _, c in parts]
            total = None if all(c is None for c in counts) else sum(
                int(p["online"].sum()) if c is None else c for p, c in parts)
            label = f"{len(parts)} round" + "s" * (len(parts) > 1)
            pooled.append(summarise(name, label, "", pd.concat([p for p, _ in parts]), total))
    return rounds, pooled


def markdown(rows: list[dict]) -> str:
    def ci(r):
        return "" if r["ci_low"] is None else f" [{r['ci_low']:+.3f}, {r['ci_high']:+.3f}]"

    lines = ["| lineage | round | status | pairs | before | online, unfused | fused | fused - online |",
             "|---|---|---|---|---|---|---|---|"]
    lines += [f"| {r['lineage']} | {r['round']} | {r['status']} | {r['n']} | {r['sr_before']:.3f} | "
              f"{r['sr_online']:.3f} | {r['sr_fused']:.3f} | {r['fused_minus_online']:+.3f}{ci(r)} |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.fusion", description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", required=True, help="a bench.secl store (the directory holding mlflow.db)")
    ap.add_argument("--experiment", default="bench-secl")
    ap.add_argument("--lineage", action="append", default=None, help="a lineage's secl.variant tag (repeatable; "
                    "default: every lineage that measured its online model)")
    ap.add_argument("--write", default=None, metavar="PAGE.md", help="also write both tables as a page")
    args = ap.parse_args(argv)
    t0 = time.perf_counter()
    try:
        client = store.open_store(Path(args.work).resolve())
        rounds, pooled = read(client, args.experiment, args.lineage)
    except ValueError as e:
        ap.error(str(e))
    if not rounds:
        ap.error(f"--work: no round in '{args.experiment}' measured its online model (evaluate_online)")
    text = "\n".join(["## Per round", "", markdown(rounds), "", "## Per lineage, pooled over its rounds", "",
                      markdown(pooled), ""])
    print(text)
    out = {"rounds": rounds, "lineages": pooled, "minutes": round((time.perf_counter() - t0) / 60, 2)}
    if args.write:
        from reports import results

        command = results.command_line("python -m bench.fusion", sys.argv[1:] if argv is None else argv)
        prov = results.provenance(command, Path(args.work), "-", out["minutes"])
        prov.pop("config digest")
        dest = Path(args.write)
        dest.parent.mkdir(parents=True, exist_ok=True)
        header = "<!-- generated by bench/fusion.py from a store's MLflow runs; do not edit: rerun the command -->"
        dest.write_text("\n".join([header, "# What the fusion kept of each round", "",
                                    *(f"- **{k}**: {v}" for k, v in prov.items()), "", __doc__.split("\n\n")[2], "",
                                    text]))
        print(f"page: {dest}")
    print(json.dumps(out, default=float))
    return out


if __name__ == "__main__":
    main()
