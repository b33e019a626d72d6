"""Status-monitor quality on held-out EC-Gen episodes (paper table 4 and table 3).

    python -m bench.monitor [--checkpoint DIR] [--grid ecgen] [--episodes 12] [--seed 777] [--data DIR]

Generates EC-Gen episodes with a seed the training data did not use (or reads `--data`), runs
the monitor at every step with the labelled thought memory M_{t-1} (teacher forcing, as the
labels were written), and compares its status with the EC-Gen label:

* `monitor_f1`: F1 averaged over Initial, New-subtask and Error (Normal left out so the
  dominant class does not inflate it, as in the paper);
* `error_detection_rate`: share of injected errors for which the monitor says Error on at least
  one step of the labelled Error window.

Last line: JSON with those two fields, per-status precision / recall / F1 and the confusion matrix.
"""
from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np
import torch

from envs.ecgen import ECGenConfig
from envs.ecgen_data import generate, load_ecgen
from envs.settings import load_grid
from envs.thoughts import ERROR, STATUSES
from sentinel.checkpoint import load_deployed
from sentinel.config import SMOKE_CHECKPOINT
from sentinel.data import build_dataset

SCORED = ("initial", "new_subtask", "error")


@torch.inference_mode()
def predict_statuses(policy, episodes, batch: int = 512) -> np.ndarray:
    ds = build_dataset(episodes, policy.tokenizer, policy.cfg)
    out = []
    for i in range(0, len(ds), batch):
        b = ds.batch(torch.arange(i, min(i + batch, len(ds))))
        _, context = policy.encode(b["state"], policy.prefix_tokens(b["instr"], b["mem_in"]))
        out.append(policy.status_logits(context).argmax(-1))
    return torch.cat(out).numpy()


def scores(labels: np.ndarray, pred: np.ndarray) -> dict:
    per = {}
    for name in SCORED:
        k = STATUSES.index(name)
        tp, fp, fn = int(((pred == k) & (labels == k)).sum()), int(((pred == k) & (labels != k)).sum()), \
            int(((pred != k) & (labels == k)).sum())
        p, r = tp / max(tp + fp, 1), tp / max(tp + fn, 1)
        per[name] = {"precision": round(p, 4), "recall": round(r, 4),
                     "f1": round(2 * p * r / max(p + r, 1e-12), 4), "support": int((labels == k).sum())}
    confusion = [[int(((labels == i) & (pred == j)).sum()) for j in range(len(STATUSES))] for i in range(len(STATUSES))]
    return {"per_status": per, "confusion (rows: label, cols: predicted; order " + "/".join(STATUSES) + ")": confusion,
            "monitor_f1": round(float(np.mean([per[n]["f1"] for n in SCORED])), 4)}


def error_detection(episodes, pred: np.ndarray) -> tuple[float, int]:
    detected = total = 0
    at = 0
    for ep in episodes:
        T = len(ep.actions)
        status, p = np.asarray(ep.status), pred[at:at + T]
        at += T
        if ep.error is not None and (status == ERROR).any():
            total += 1
            detected += int((p[status == ERROR] == ERROR).any())
    return detected / max(total, 1), total


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m bench.monitor", description=__doc__.split("\n\n")[0])
    ap.add_argument("--checkpoint", default=SMOKE_CHECKPOINT)
    ap.add_argument("--grid", default="ecgen", help="EC-Gen source settings")
    ap.add_argument("--episodes", type=int, default=12, help="held-out episode attempts per setting")
    ap.add_argument("--seed", type=int, default=777, help="EC-Gen seed (training used another)")
    ap.add_argument("--data", default=None, help="existing EC-Gen directory to score instead of generating")
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    policy = load_deployed(args.checkpoint)
    with tempfile.TemporaryDirectory() as tmp:
        data = Path(args.data or tmp)
        if args.data is None:
            generate(list(load_grid(args.grid).settings), args.episodes, ECGenConfig(seed=args.seed), data,
                     workers=args.workers)
        episodes = load_ecgen(data)
    pred = predict_statuses(policy, episodes)
    labels = np.concatenate([np.asarray(ep.status) for ep in episodes])
    out = scores(labels, pred)
    rate, n_err = error_detection(episodes, pred)
    out |= {"error_detection_rate": round(rate, 4), "errors": n_err, "episodes": len(episodes),
            "steps": int(len(labels)), "monitor": policy.cfg.monitor, "checkpoint": str(args.checkpoint)}
    print(json.dumps(out))
    return out


if __name__ == "__main__":
    main()
