"""Architecture ablation on a settings grid, logged to MLflow: full Sentinel vs w/o SM, nominal
and under the paper's disturbed setting.

    python -m bench.architecture --full DIR --wo-sm DIR [--grid default] [--episodes 10] [--workers 2]

* full: the Sentinel policy with its status monitor E_sm (`monitor='expert'`);
* w/o SM: the same model trained on the same EC-Gen data, with the status predicted as a token
  by the encoder before its thought (`monitor='token'`, the paper's "w/o SM");
* disturbed: every setting plus the paper's action disturbance (5% of steps, magnitude 0.1),
  unless the setting already has one.

Each (model, condition, setting) cell is a `workers.measure_setting` run (same seeds for every
model) in a pool of worker processes. The MLflow run (experiment `secl-ablation`, or
`--experiment`) gets `sr.<model>.<condition>.<setting>`, `mean_sr.<model>.<condition>`, the
table as `ablation/table.json` and `ablation/table.md`. Last line: JSON of the mean SRs.
"""
from __future__ import annotations

import argparse
import json
import os
from concurrent.futures import ProcessPoolExecutor
from multiprocessing import get_context

import pandas as pd

from envs.settings import Setting, WrapperSpec, load_grid

DISTURBANCE = WrapperSpec(name="action_disturbance", kwargs={"prob": 0.05, "magnitude": 0.1})


def disturbed(setting: Setting) -> Setting:
    if any(w.name == "action_disturbance" for w in setting.wrappers):
        return setting
    return setting.model_copy(update={"wrappers": [*setting.wrappers, DISTURBANCE]})


def _measure(job: tuple[str, str, str, Setting, int]) -> dict:
    from sentinel.workers import measure_setting

    model, checkpoint, condition, setting, episodes = job
    r = measure_setting(checkpoint, setting, episodes)
    return {"model": model, "condition": condition, "setting": setting.name, "sr": r.sr,
            "successes": r.successes, "episodes": r.episodes, "reasoning_fraction": r.reasoning_fraction}


def markdown(table: pd.DataFrame) -> str:
    wide = table.pivot_table(index="setting", columns=["condition", "model"], values="sr")
    cols = [(c, m) for c in ("nominal", "disturbed") for m in ("full", "wo_sm") if (c, m) in wide.columns]
    head = "| setting | " + " | ".join(f"{m.replace('wo_sm', 'w/o SM')} ({c})" for c, m in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for s, row in wide.iterrows():
        lines.append(f"| {s} | " + " | ".join(f"{row[c]:.2f}" for c in cols) + " |")
    means = table.groupby(["condition", "model"])["sr"].mean()
    lines.append("| **mean** | " + " | ".join(f"**{means[c]:.3f}**" for c in cols) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.architecture", description=__doc__.split("\n\n")[0])
    ap.add_argument("--full", required=True, help="checkpoint of the full model (monitor='expert')")
    ap.add_argument("--wo-sm", required=True, help="checkpoint of the w/o SM model (monitor='token')")
    ap.add_argument("--grid", default="default")
    ap.add_argument("--episodes", type=int, default=10, help="episodes per setting and cell")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--experiment", default="secl-ablation")
    args = ap.parse_args(argv)
    from sentinel.checkpoint import load_deployed

    for name, ck in (("full", args.full), ("wo_sm", args.wo_sm)):
        want = "expert" if name == "full" else "token"
        if load_deployed(ck).cfg.monitor != want:
            raise ValueError(f"--{name.replace('_', '-')}: checkpoint {ck} has monitor="
                             f"'{load_deployed(ck).cfg.monitor}', expected '{want}'")
    import mlflow

    mlflow.set_experiment(args.experiment)  # fails fast if the tracking server is unreachable
    settings = list(load_grid(args.grid).settings)
    jobs = [(m, ck, cond, disturbed(s) if cond == "disturbed" else s, args.episodes)
            for m, ck in (("full", args.full), ("wo_sm", args.wo_sm))
            for cond in ("nominal", "disturbed") for s in settings]
    os.environ.setdefault("SECL_TORCH_THREADS", "1")
    rows = []
    with ProcessPoolExecutor(args.workers, mp_context=get_context("spawn")) as pool:
        for i, row in enumerate(pool.map(_measure, jobs), 1):
            rows.append(row)
            print(f"[{i}/{len(jobs)}] {row['model']:6s} {row['condition']:9s} {row['setting']}: {row['sr']:.2f}",
                  flush=True)
    table = pd.DataFrame(rows)
    md = markdown(table)
    means = {f"{m}.{c}": float(v) for (m, c), v in table.groupby(["model", "condition"])["sr"].mean().items()}
    with mlflow.start_run(run_name="architecture-ablation", tags={"secl.kind": "ablation"}):
        mlflow.log_params({"grid": args.grid, "episodes": args.episodes, "full": args.full, "wo_sm": args.wo_sm,
                           "disturbance": json.dumps(DISTURBANCE.kwargs)})
        mlflow.log_metrics({f"sr/{r['model']}/{r['condition']}/{r['setting']}": r["sr"] for r in rows}
                           | {f"mean_sr/{k}": v for k, v in means.items()})
        mlflow.log_table(table, "ablation/table.json")
        mlflow.log_text(md, "ablation/table.md")
    print(md)
    print(json.dumps({"mean_sr": means, "episodes": args.episodes, "settings": len(settings)}))
    return means


if __name__ == "__main__":
    main()
