"""The round x setting success-rate matrix and its continual-learning metrics (forgetting,
backward and forward transfer); drawn by reports/ (`reports.figures.heatmap`), logged by
sentinel/tracking.py.

The matrix is a pandas DataFrame: index = round (0 = the pretrained base policy), columns =
setting names, values = success rate in [0, 1]. Definitions, for round k and setting h:
- mean SR:     mean_h SR_k(h)
- forgetting:  F_k(h) = max(0, max_{j<k} SR_j(h) - SR_k(h))   (max-over-history; 0 at round 0)
- BWT:         BWT_k = mean_h (SR_k(h) - SR_0(h))             (backward transfer vs round 0)
A cell a round did not measure (`schedule.rotate`: the setting was not in that round's sample)
counts, in these metrics, as the setting's last measured SR (`carried`); the matrix itself, its
table and its heatmap keep it empty.
"""
from __future__ import annotations

import pandas as pd


def matrix_from_rows(rows: dict[int, dict[str, float]]) -> pd.DataFrame:
    m = pd.DataFrame.from_dict(rows, orient="index").sort_index()
    m.index.name = "round"
    return m


def with_row(matrix: pd.DataFrame, round_: int, row: dict[str, float]) -> pd.DataFrame:
    """`matrix` with row `round_` set to `row`. Nothing is dropped: settings the matrix has not
    seen become new columns (empty in earlier rounds), columns missing from `row` stay empty in
    this round."""
    m = matrix.copy()
    for setting in row:
        if setting not in m.columns:
            m[setting] = float("nan")
    m.loc[round_] = pd.Series(row, dtype=float).reindex(m.columns)
    m.index.name = "round"
    return m.sort_index()


def grid_change(matrix: pd.DataFrame, settings: list[str]) -> dict[str, list[str]]:
    """Settings a grid adds to, and drops from, the matrix's columns."""
    return {"added": sorted(set(settings) - set(matrix.columns)),
            "removed": sorted(set(matrix.columns) - set(settings))}


def carried(matrix: pd.DataFrame) -> pd.DataFrame:
    """The matrix with each unmeasured cell after a setting's first measure set to its last measured SR."""
    return matrix.ffill()


def forgetting(matrix: pd.DataFrame) -> pd.DataFrame:
    m = carried(matrix)
    best_before = m.cummax().shift(1)
    return (best_before - m).clip(lower=0).fillna(0.0)


def round_metrics(matrix: pd.DataFrame) -> pd.DataFrame:
    """Per round: mean_sr, mean_forgetting, max_forgetting, bwt. A setting that joined the grid
    later (a grid change, or the frontier) counts from the round it was first measured: its own
    first SR is its baseline."""
    f, matrix = forgetting(matrix), carried(matrix)
    base = matrix.bfill().iloc[0]
    return pd.DataFrame({
        "mean_sr": matrix.mean(axis=1),
        "mean_forgetting": f.mean(axis=1),
        "max_forgetting": f.max(axis=1),
        "bwt": (matrix - base).mean(axis=1),
    })


def to_long(matrix: pd.DataFrame) -> pd.DataFrame:
    """Long form (round, setting, success_rate): what mlflow.log_table stores; cells never
    measured (a setting added or dropped by a grid change) are left out."""
    long = matrix.reset_index().melt(id_vars="round", var_name="setting", value_name="success_rate").dropna()
    return long.sort_values(["round", "setting"]).reset_index(drop=True)


def from_long(long: pd.DataFrame) -> pd.DataFrame:
    m = long.pivot(index="round", columns="setting", values="success_rate").sort_index()
    m.columns.name = None
    return m


def first_trained(history: dict[int, list[str]]) -> dict[str, int]:
    """The round in which each setting was first a boundary (trained) setting."""
    out: dict[str, int] = {}
    for k in sorted(history):
        for s in history[k]:
            out.setdefault(s, int(k))
    return out


def transfer(matrix: pd.DataFrame, history: dict[int, list[str]]) -> pd.DataFrame:
    """Per setting trained at some round, with K the last round and k_h its first training round:

    - fwt:    SR_{k_h}(h) - SR_0(h)         LIBERO's FWT (success right after learning h), against round 0
    - pre:    SR_{k_h - 1}(h) - SR_0(h)     Avalanche's forward transfer: what training on other
                                           settings did to h before h itself was trained
    - nbt:    mean_{j > k_h} (SR_{k_h}(h) - SR_j(h))            LIBERO's negative backward transfer
    - auc:    mean_{j >= k_h} SR_j(h)                            LIBERO's area under the success curve
    - bwt:    SR_K(h) - SR_{k_h}(h)         Lopez-Paz's backward transfer of h (negative = forgotten)
    nbt is empty when h was trained in the last round.
    """
    rows = []
    for s, k in sorted(first_trained(history).items(), key=lambda kv: (kv[1], kv[0])):
        if s not in matrix.columns or k not in matrix.index:
            continue
        col = matrix[s]
        base, at = col.get(0), col.get(k)
        prev = col.get(k - 1) if (k - 1) in col.index else None
        later = col[col.index > k].dropna()
        rows.append({"setting": s, "first_round": k, "sr_round0": base, "sr_after": at,
                     "fwt": at - base if pd.notna(at) and pd.notna(base) else None,
                     "pre": prev - base if prev is not None and pd.notna(prev) and pd.notna(base) else None,
                     "nbt": float((at - later).mean()) if len(later) and pd.notna(at) else None,
                     "auc": float(col[col.index >= k].dropna().mean()),
                     "bwt": float(col.dropna().iloc[-1] - at) if pd.notna(at) else None})
    return pd.DataFrame(rows, columns=["setting", "first_round", "sr_round0", "sr_after", "fwt", "pre", "nbt",
                                       "auc", "bwt"])


def best_rounds(matrix: pd.DataFrame, mastered: float) -> pd.DataFrame:
    """Per setting measured at or above `mastered` at some round: the round with its highest
    measured SR (the earliest on ties), that SR, and its last measured round and SR. These are the
    candidates of "mastered at some round, forgotten by the last" (`bench.forgetting` confirms each
    on fresh seeds: choosing the best of many noisy measures and testing on the same seeds flatters
    the best, so the logged drop alone overstates forgetting). Unmeasured cells are skipped, not
    carried."""
    rows = []
    for s in matrix.columns:
        col = matrix[s].dropna()
        if col.empty or col.max() < mastered:
            continue
        best = int(col.idxmax())  # idxmax: the first index of the maximum
        rows.append({"setting": s, "best_round": best, "sr_best": float(col.max()),
                     "last_round": int(col.index[-1]), "sr_last": float(col.iloc[-1])})
    return pd.DataFrame(rows, columns=["setting", "best_round", "sr_best", "last_round", "sr_last"])


def forgetting_class(diff: float, ci_low: float, ci_high: float, margin: float) -> str:
    """One paired comparison (last model - best round's model, 95% CI) against a forgetting margin:
    "kept" when the interval's lower end is above -margin (a loss of `margin` or more is ruled out),
    "forgot" when the whole interval lies below 0 and the estimate below -margin (a loss of more
    than `margin`, and one that is not noise), else "undecided" (more episodes would tell)."""
    if not 0 < margin < 1:
        raise ValueError(f"forgetting margin must be in (0, 1), got {margin}")
    if ci_low > -margin:
        return "kept"
    if ci_high < 0 and diff < -margin:
        return "forgot"
    return "undecided"
