"""Arms x rounds of the SECL loop through the real flows, judged paired on held-out seeds.

    python -m bench.secl [--arms default] [--rounds 3] [--checkpoint tests/data/smoke_policy]
                         [--profile default] [--set KEY=VALUE ...] [--work DIR] [--workers 2]

The `ablation` flow (`flows/ablation.py`, which lists the arms) in a Prefect test server and an
MLflow SQLite store under `--work` (default: a new temporary directory; pass the same one to
resume: an arm's finished rounds are not run again, and a model already judged by the final
evaluation is not simulated again). W_base is `--checkpoint`, registered once through the
pretrain flow as `bench-base`; arm lineages are `bench-<arm>`.

Prints the arms' table and Table 4 and, last, one JSON object: `boundary_gain`,
`boundary_gain_ci_low`, `mastered_drop` (positive = worse) of the first arm, `control_gain`
(when run), `arms` (all of them), `rounds`, `minutes`.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from pathlib import Path

from flows.ablation import ARMS, check_arms
from sentinel import overrides as ov
from sentinel.config import loop_config


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.secl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--arms", default="default", help=f"comma-separated, of {', '.join(ARMS)}")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--checkpoint", default="tests/data/smoke_policy", help="W_base")
    ov.add_arguments(ap, ["default", "smoke"])
    ap.add_argument("--work", default=None, help="state directory (reuse it to resume)")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    arms = args.arms.split(",")
    try:
        check_arms(arms, args.rounds)
        loop_config(args.profile, args.overrides)  # bad overrides fail before anything starts
    except ValueError as e:
        ap.error(str(e))
    work = Path(args.work or tempfile.mkdtemp(prefix="secl-bench-secl-")).resolve()
    work.mkdir(parents=True, exist_ok=True)
    os.environ.update(PREFECT_HOME=str(work / "prefect"), PREFECT_LOCAL_STORAGE_PATH=str(work / "storage"),
                      SECL_CACHE=str(work / "cache"), SECL_WORK_DIR=str(work / "work"),
                      PREFECT_SERVER_ANALYTICS_ENABLED="false", MLFLOW_DISABLE_TELEMETRY="true")
    from mlflow.tracking import MlflowClient
    from prefect.testing.utilities import prefect_test_harness

    from flows.ablation import ablation
    from flows.pretrain import pretrain
    from sentinel.config import TrackingConfig

    t0 = time.perf_counter()
    uri = f"sqlite:///{work}/mlflow.db"
    client = MlflowClient(uri, uri)
    if client.get_experiment_by_name("bench-secl") is None:
        client.create_experiment("bench-secl", artifact_location=str(work / "artifacts"))
    base = TrackingConfig(tracking_uri=uri, experiment="bench-secl", model_name="bench-base").model_dump()
    with prefect_test_harness(server_startup_timeout=120):
        pretrain(profile=args.profile, overrides={"tracking": base, "checkpoint": args.checkpoint})
        out = ablation(arms=arms, rounds=args.rounds, profile=args.profile,
                       overrides={**ov.as_mapping(args.overrides), "tracking": base}, prefix="bench",
                       workers=args.workers)
    out |= {"minutes": round((time.perf_counter() - t0) / 60, 1), "work": str(work)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
