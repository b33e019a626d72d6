"""python -m reports --experiment secl --out DIR [--lineage NAME ...] [--tracking-uri URI]

Writes one self-contained HTML report (DIR/secl_report.html) of an experiment's lineages: SR per
setting over rounds with intervals, the round x setting heatmap, forgetting, BWT and transfer
(FWT, NBT, AUC; definitions in the report), boundary history, the variant comparison and each
round's paired before/after tables and videos. The tracking server defaults to
MLFLOW_TRACKING_URI (scripts/env.sh sets it to the local server).
"""
from __future__ import annotations

import argparse
import os
import sys

from mlflow.tracking import MlflowClient

from reports import report


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m reports", description=__doc__.split("\n\n")[0])
    ap.add_argument("--experiment", required=True, help="MLflow experiment name (e.g. secl, secl-smoke)")
    ap.add_argument("--out", required=True, help="directory for secl_report.html")
    ap.add_argument("--lineage", action="append", help="registered model name of a lineage (repeat; default: all)")
    ap.add_argument("--alias", default="deployed", help="alias of each lineage's deployed version")
    ap.add_argument("--tracking-uri", default=os.environ.get("MLFLOW_TRACKING_URI"),
                    help="default: $MLFLOW_TRACKING_URI")
    ap.add_argument("--no-videos", action="store_true", help="leave rollout videos out of the page")
    args = ap.parse_args(argv)
    if not args.tracking_uri:
        ap.error("--tracking-uri: not given and MLFLOW_TRACKING_URI is not set (source scripts/env.sh)")
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    client = MlflowClient(args.tracking_uri, args.tracking_uri)
    try:
        path = report.write(client, args.experiment, args.out, args.alias, args.lineage, not args.no_videos)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(path)
    return 0


if __name__ == "__main__":
    sys.exit(main())
