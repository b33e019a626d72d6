"""Arms x rounds of the SECL loop through the real flows, judged paired on held-out seeds.

    python -m bench.secl [--arms default] [--rounds 3] [--retries 2] [--replicates 1] [--control-replicates R]
                         [--final dev|confirm|test]
                         [--checkpoint tests/data/smoke_policy] [--profile default] [--set KEY=VALUE ...]
                         [--work DIR] [--workers 2] [--write docs/results/secl.md [--readme README.md]]

The `ablation` flow (`flows/ablation.py`, which lists the arms) in a Prefect test server and an
MLflow SQLite store under `--work` (default: a new temporary directory; pass the same one to
resume: an arm's finished rounds are not run again, and a model already judged by the final
evaluation is not simulated again). W_base is `--checkpoint`, registered once through the
pretrain flow as `bench-base`; arm lineages are `bench-<arm>`.

The final evaluation reads the dev seed block (`--final dev`, the default: the seeds every default
was chosen on), the confirm block (`--final confirm`: fresh starts that no decision reads, to check
during development that a dev result holds off the seeds it was chosen on) or the sealed test
block (`--final test`: read by nothing else, `envs/seeds.py`); run that once, for the final table.
On a finished store, rerunning with another `--final` runs only the final evaluation.
`--replicates R` runs each arm R times from the same W_base,
each replicate with its own collection seeds and training seed and its own lineage
(`--control-replicates` gives the arms after the first fewer). Arms compare
at equal learning rounds: `--rounds` counts promoted rounds, a rejected one retried on fresh
collection seeds up to `--retries` times (the table reports promoted and rejected per model).

Prints the table of every deployed model and Table 4 and, last, one JSON object: `boundary_gain`,
`boundary_gain_ci_low`, `mastered_drop` (positive = worse) of the first arm's replicate 0,
`replicate_gain` and `replicate_gain_ci` (its mean over replicates with the hierarchical
interval), `control_gain` (when run), `arms` (every deployed model), `pooled` (per arm over its
replicates), `recollect_aa`, `final`, `replicates`, `rounds`, `retries`, `ablation_run_id`,
`config_digest`, `minutes`. `--write PAGE.md` writes the results page from the ablation run's
MLflow tables (`reports/results.py`): the tables and the figure with the command, commit, config
digest and store that regenerate them; `--readme FILE.md` also puts its final table and replicate
means between FILE's `<!-- generated:results begin -->` and `<!-- generated:results end -->`.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from envs import seeds
from flows.ablation import ARMS, check_arms
from sentinel import overrides as ov
from sentinel.config import loop_config


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.secl", description=__doc__.split("\n\n")[0])
    ap.add_argument("--arms", default="default", help=f"comma-separated, of {', '.join(ARMS)}")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--replicates", type=int, default=1, help="replicates of each arm (own seeds and lineage)")
    ap.add_argument("--control-replicates", type=int, default=None,
                    help="replicates of the arms after the first (default: --replicates)")
    ap.add_argument("--retries", type=int, default=2, help="a rejected round is retried up to this many times "
                    "(arms compare at equal promoted rounds; 0: a rejected round counts)")
    ap.add_argument("--final", choices=list(seeds.BLOCKS), default="dev",
                    help="seed block of the final evaluation: 'dev' (what decided), 'confirm' (fresh starts no "
                         "decision reads) or 'test' (the sealed block, read once)")
    ap.add_argument("--checkpoint", default="tests/data/smoke_policy", help="W_base")
    ov.add_arguments(ap, ["default", "smoke", "frontier"])
    ap.add_argument("--work", default=None, help="state directory (reuse it to resume)")
    ap.add_argument("--workers", type=int, default=2, help="processes of the final evaluation (the rounds run on "
                    "the profile's Dask cluster: --set runner.n_workers=N)")
    ap.add_argument("--write", default=None, metavar="PAGE.md",
                    help="write the results page (and its figure beside it) from what the ablation logged "
                         "(reports/results.py), e.g. docs/results/secl.md")
    ap.add_argument("--readme", default=None, metavar="FILE.md",
                    help="with --write: also put the page's final table and replicate means between FILE's "
                         "'<!-- generated:results begin/end -->' markers, e.g. README.md")
    args = ap.parse_args(argv)
    arms = args.arms.split(",")
    try:
        if args.readme:
            from reports import results

            if not args.write:
                raise ValueError("--readme needs --write (the page whose tables it quotes)")
            results.check_markers(Path(args.readme), "results")
        check_arms(arms, args.rounds, args.replicates, args.final, args.retries, args.control_replicates)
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
                       workers=args.workers, replicates=args.replicates, final=args.final,
                       retries=args.retries, control_replicates=args.control_replicates)
    out |= {"minutes": round((time.perf_counter() - t0) / 60, 1), "work": str(work)}
    if args.write:
        from reports import results

        command = results.command_line("python -m bench.secl", sys.argv[1:] if argv is None else argv)
        page = results.write(out, client, Path(args.write),
                             results.provenance(command, work, out["config_digest"], out["minutes"]),
                             readme=Path(args.readme) if args.readme else None)
        print(f"results page: {page}")
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
