"""The gate's task-family rule replayed on a store's logged rounds: which would it have rejected?

    python -m bench.regate --store .secl/bench-dev-frontier-v2 [--experiment bench-secl] [--family-alpha 0.05]

For every finished learning round in the store, the deployed model's and the candidate's logged
per-episode outcomes (`evaluation/episodes.json`, extensions included) are paired again and pooled
per task family (each setting's family from the round's own `grid.yaml`), with the Bonferroni
intervals of `gate.families: harm` (`sentinel.secl.gate.family_verdicts`); a round the rule would
have rejected is marked. A replay judges each round as it was logged: after a round the rule would
have rejected, the lineage would have gone on from another model, which no replay can tell. `--store`
is a directory holding `mlflow.db` or a tracking URI. Last line: one JSON object, `rounds` with each
round's logged decision, its families' rows and the rule's.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.tracking import MlflowClient

from envs.settings import load_grid
from reports.gather import read_table
from sentinel.config import GateConfig
from sentinel.secl import gate


def tracking_uri(store: str) -> str:
    return store if "://" in store else f"sqlite:///{Path(store).resolve() / 'mlflow.db'}"


def round_pairs(client: MlflowClient, run_id: str, tmp: str) -> tuple[pd.DataFrame, dict[str, str]] | None:
    """(setting, seed, before, after) of a round run's logged evaluation, and each setting's family
    from its `grid.yaml`; None when the run logged no evaluation."""
    episodes = read_table(client, run_id, "evaluation/episodes.json", tmp)
    try:
        grid = load_grid(client.download_artifacts(run_id, "grid.yaml", tmp))
    except (MlflowException, OSError):  # a round that failed before its verdict logged none of it
        return None
    if episodes is None:
        return None
    key = ["setting", "seed"]
    cand = episodes["model"] == "candidate"
    side = {name: episodes[rows][[*key, "success"]].rename(columns={"success": name})
            for name, rows in (("before", ~cand), ("after", cand))}
    pairs = side["before"].merge(side["after"], on=key).astype({"before": int, "after": int})
    return pairs, {s.name: s.family for s in grid.settings}


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.regate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--store", required=True, help="directory with mlflow.db, or a tracking URI")
    ap.add_argument("--experiment", default="bench-secl")
    ap.add_argument("--family-alpha", type=float, default=GateConfig().family_alpha)
    ap.add_argument("--bootstrap", type=int, default=10_000)
    args = ap.parse_args(argv)
    cfg = GateConfig(families="harm", family_alpha=args.family_alpha)
    client = MlflowClient(tracking_uri(args.store))
    exp = client.get_experiment_by_name(args.experiment)
    if exp is None:
        raise SystemExit(f"--experiment: no experiment {args.experiment!r} in {args.store}")
    runs = client.search_runs([exp.experiment_id], "tags.`secl.round` != '0'", max_results=5000)
    runs = [r for r in runs if r.info.status == "FINISHED" and "gate/promote" in r.data.metrics]
    runs.sort(key=lambda r: (r.data.tags.get("secl.variant", ""), r.data.tags.get("secl.replicate", ""),
                             int(r.data.tags["secl.round"]), r.info.start_time))
    out, tmp = [], tempfile.mkdtemp()
    print(f"gate.families 'harm', family_alpha {cfg.family_alpha:g}, replayed on {len(runs)} logged rounds "
          f"of {args.store} ({args.experiment})")
    for r in runs:
        got = round_pairs(client, r.info.run_id, tmp)
        if got is None:
            print(f"round run {r.info.run_id}: no evaluation/episodes.json or grid.yaml, skipped")
            continue
        rows = [v.as_dict() for v in gate.family_verdicts(*got, cfg, args.bootstrap)]
        lost = gate.harmed(rows, cfg)
        t = r.data.tags
        row = {"variant": t.get("secl.variant", ""), "replicate": t.get("secl.replicate", ""),
               "round": int(t["secl.round"]), "run_id": r.info.run_id,
               "promoted": bool(r.data.metrics["gate/promote"]), "family_rule_rejects": lost is not None,
               "families": rows}
        out.append(row)
        fams = "  ".join(f"{f['scope']} {f['diff']:+.3f} [{f['ci_low']:+.3f}, {f['ci_high']:+.3f}]" for f in rows)
        print(f"{row['variant']:>12s} r{row['replicate'] or '0'} round {row['round']:2d} "
              f"{'promoted' if row['promoted'] else 'rejected'}{'  -> family rule rejects' if lost else ''}: {fams}")
    would = [f"{r['variant']}/{r['round']}" for r in out if r["promoted"] and r["family_rule_rejects"]]
    print(f"promoted rounds the family rule would have rejected: {len(would)} of "
          f"{sum(r['promoted'] for r in out)} ({', '.join(would) or 'none'})")
    result = {"store": args.store, "experiment": args.experiment, "family_alpha": cfg.family_alpha, "rounds": out}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
