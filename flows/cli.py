"""Small command-line helpers around the flows.

    python -m flows.cli has-model --profile smoke     exit 0 if the profile's model has its deployed alias
    python -m flows.cli ensure-automations            create Prefect's zombie-flow automation (idempotent)
    python -m flows.cli reconcile --profile default   end what a crashed flow run left in Running

`--set KEY=VALUE` changes one field of the profile (e.g. `--set tracking.model_name=my-policy`).
"""
from __future__ import annotations

import argparse
import sys

from sentinel import overrides as ov
from sentinel import tracking
from sentinel.config import loop_config, profile_names


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m flows.cli")
    sub = ap.add_subparsers(dest="cmd", required=True)
    hm = sub.add_parser("has-model", help="exit 0 if the profile's registered model has its deployed alias")
    ov.add_arguments(hm, profile_names())
    sub.add_parser("ensure-automations", help="create the automation that marks flow runs without heartbeats Crashed")
    rc = sub.add_parser("reconcile", help="mark orphaned subflows Crashed and their MLflow runs FAILED")
    ov.add_arguments(rc, profile_names())
    args = ap.parse_args(argv)
    if args.cmd == "has-model":
        cfg = loop_config(args.profile, args.overrides).tracking
        return 0 if tracking.has_alias(tracking.connect(cfg), cfg) else 1
    if args.cmd == "ensure-automations":
        from flows.recovery import ZOMBIE_AUTOMATION, ensure_zombie_automation

        print(f"automation '{ZOMBIE_AUTOMATION}': {ensure_zombie_automation()}")
        return 0
    if args.cmd == "reconcile":
        from flows.recovery import reconcile

        cfg = loop_config(args.profile, args.overrides).tracking
        out = reconcile(tracking.connect(cfg), cfg.experiment)
        print(f"{len(out['subflows'])} subflow run(s) marked Crashed, {len(out['mlflow_runs'])} MLflow run(s) FAILED")
        return 0
    return 2


if __name__ == "__main__":
    sys.exit(main())
