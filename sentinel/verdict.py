"""Paired verdicts: did a candidate change the success rate, on identical starts?

Two models evaluated on the same (setting, env seed) pairs see the same initial state and the
same flow noise (the sampler seed derives from the env seed, `sentinel.rollout`), so most of
the episode-to-episode noise cancels in the per-pair difference. Per setting and pooled over a
set of settings:

- `diff`: mean over pairs of success_after - success_before (each episode weighs the same);
- an exact McNemar test: under H0 the discordant pairs split 50/50 between gained (0 -> 1) and
  lost (1 -> 0), two-sided binomial p-value;
- a paired bootstrap interval of `diff`: pairs resampled with replacement within each setting
  (stratified, so a pooled interval keeps each setting's episode count), percentile interval.

`discordance` is the share of pairs whose outcomes differ; for the same model run twice (an
A/A check) it is the noise floor of "same seed, same start".
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
import pandas as pd

from sentinel.boundary import SettingResult


@dataclass(frozen=True)
class Verdict:
    scope: str          # a setting name, or a label for a pooled set ("boundary", "mastered")
    settings: int
    n: int              # pairs
    sr_before: float
    sr_after: float
    diff: float         # sr_after - sr_before, paired
    ci_low: float
    ci_high: float
    gained: int         # pairs 0 -> 1
    lost: int           # pairs 1 -> 0
    p_value: float      # exact McNemar, two-sided

    @property
    def discordance(self) -> float:
        return (self.gained + self.lost) / self.n if self.n else 0.0

    def as_dict(self) -> dict:
        return asdict(self) | {"discordance": self.discordance}

    def describe(self) -> str:
        return (f"{self.scope}: {self.sr_before:.3f} -> {self.sr_after:.3f} ({self.diff:+.3f}, 95% CI "
                f"[{self.ci_low:+.3f}, {self.ci_high:+.3f}]; {self.gained} gained, {self.lost} lost of {self.n} "
                f"pairs, McNemar p = {self.p_value:.3g})")


def mcnemar_exact(gained: int, lost: int) -> float:
    """Two-sided exact McNemar p-value: P(a split at least this uneven | Binomial(gained+lost, 1/2))."""
    if gained < 0 or lost < 0:
        raise ValueError(f"mcnemar_exact: counts must be >= 0, got gained={gained}, lost={lost}")
    n, k = gained + lost, min(gained, lost)
    if n == 0:
        return 1.0
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0 ** n
    return min(1.0, 2.0 * tail)


def outcomes_table(results: list[SettingResult], model: str = "") -> pd.DataFrame:
    """One row per episode: model, setting, seed, its seed namespace, success, steps, reasoning (the
    MLflow table)."""
    cols = ["model", "setting", "seed", "namespace", "success", "steps", "reasoning"]
    rows = [{"model": model, "setting": r.setting, "seed": e.seed, "namespace": e.namespace, "success": bool(e.success),
             "steps": e.steps, "reasoning": e.reasoning} for r in results for e in r.outcomes]
    return pd.DataFrame(rows, columns=cols)


def pair(before: list[SettingResult], after: list[SettingResult], settings: list[str] | None = None) -> pd.DataFrame:
    """(setting, seed, before, after) for every seed both evaluated, in the given settings (default:
    all the two share). A setting evaluated by one side only, or results without per-episode
    outcomes, are an error: a paired verdict on partial data would be silently wrong."""
    b = {r.setting: r for r in before}
    a = {r.setting: r for r in after}
    names = settings if settings is not None else [s for s in b if s in a]
    rows = []
    for name in names:
        if name not in b or name not in a:
            side = "before" if name not in b else "after"
            raise ValueError(f"pair: setting '{name}' has no {side} result")
        if not b[name].outcomes or not a[name].outcomes:
            raise ValueError(f"pair: setting '{name}' has no per-episode outcomes to pair")
        sb = {e.seed: e.success for e in b[name].outcomes}
        sa = {e.seed: e.success for e in a[name].outcomes}
        common = sorted(set(sb) & set(sa))
        if not common:
            raise ValueError(f"pair: setting '{name}' shares no seed between before and after")
        rows += [{"setting": name, "seed": s, "before": int(sb[s]), "after": int(sa[s])} for s in common]
    return pd.DataFrame(rows, columns=["setting", "seed", "before", "after"])


def discordant(pairs: pd.DataFrame) -> tuple[int, int, int]:
    """(gained, lost, n) of `pairs` (from `pair`): pairs 0 -> 1, pairs 1 -> 0, and all pairs."""
    d = (pairs["after"] - pairs["before"]).to_numpy()
    return int((d > 0).sum()), int((d < 0).sum()), len(d)


def compare(pairs: pd.DataFrame, scope: str = "pooled", boot: int = 10_000, level: float = 0.95,
            seed: int = 0) -> Verdict:
    """Paired verdict over `pairs` (from `pair`): diff, exact McNemar, stratified bootstrap CI."""
    if not 0 < level < 1:
        raise ValueError(f"compare: level must be in (0, 1), got {level}")
    if pairs.empty:
        return Verdict(scope, 0, 0, float("nan"), float("nan"), float("nan"), float("nan"), float("nan"), 0, 0, 1.0)
    d = (pairs["after"] - pairs["before"]).to_numpy()
    gained, lost, n = discordant(pairs)
    rng = np.random.default_rng(seed)
    total = np.zeros(boot)
    for _, g in pairs.groupby("setting", sort=True):
        ds = (g["after"] - g["before"]).to_numpy()
        total += ds[rng.integers(0, len(ds), size=(boot, len(ds)))].sum(1)
    lo, hi = np.quantile(total / n, [(1 - level) / 2, 1 - (1 - level) / 2])
    return Verdict(scope, int(pairs["setting"].nunique()), n, float(pairs["before"].mean()),
                   float(pairs["after"].mean()), float(d.mean()), float(lo), float(hi), gained, lost,
                   mcnemar_exact(gained, lost))


def per_setting(pairs: pd.DataFrame, boot: int = 10_000, seed: int = 0) -> list[Verdict]:
    return [compare(g, scope=str(name), boot=boot, seed=seed) for name, g in pairs.groupby("setting", sort=False)]


def verdict_table(pairs: pd.DataFrame, groups: dict[str, list[str]], boot: int = 10_000,
                  seed: int = 0) -> pd.DataFrame:
    """Per-setting verdicts, then one pooled verdict per named group of settings (empty groups skipped)."""
    rows = [v.as_dict() | {"pooled": False} for v in per_setting(pairs, boot, seed)]
    for label, names in groups.items():
        sub = pairs[pairs["setting"].isin(names)]
        if not sub.empty:
            rows.append(compare(sub, label, boot, seed=seed).as_dict() | {"pooled": True})
    return pd.DataFrame(rows)


def pooled(table: pd.DataFrame) -> dict[str, dict]:
    """The pooled rows of a `verdict_table`, by group label ("boundary", "mastered", ...)."""
    return {row["scope"]: row for row in table[table.pooled].to_dict("records")}


def gain_and_drop(table: pd.DataFrame) -> dict:
    """A candidate's verdict in one row: the pooled paired change on the boundary settings (gain) and
    on the mastered ones (drop: positive = worse), with their 95% intervals, McNemar p and pairs;
    None where the table has no such group."""
    rows = pooled(table)
    b, m = rows.get("boundary"), rows.get("mastered")
    return {"boundary_gain": b and b["diff"], "boundary_ci": b and [b["ci_low"], b["ci_high"]],
            "boundary_p": b and b["p_value"], "boundary_pairs": b and b["n"],
            "mastered_drop": m and -m["diff"], "mastered_diff_ci": m and [m["ci_low"], m["ci_high"]],
            "mastered_pairs": m and m["n"]}


def setting_diffs(table: pd.DataFrame, names: list[str]) -> dict[str, float]:
    """The per-setting paired change of each setting in `names` (3 decimals)."""
    return {r["scope"]: round(r["diff"], 3) for r in table[~table.pooled].to_dict("records") if r["scope"] in names}


def replicate_interval(replicates: list[pd.DataFrame], boot: int = 10_000, level: float = 0.95,
                       seed: int = 0) -> dict:
    """The mean paired change over replicates of one arm (each a `pair` table on the same seeds),
    with a hierarchical bootstrap interval: each resample draws replicates with replacement, then
    each drawn replicate's pairs within each setting (as `compare` does), so the interval holds the
    replicate-to-replicate variance as well as the evaluation starts'. With one replicate it is
    `compare`'s stratified interval. {"diff", "ci_low", "ci_high", "replicates", "per_replicate", "n"}."""
    if not replicates or any(p.empty for p in replicates):
        raise ValueError("replicate_interval: every replicate needs paired episodes")
    rng = np.random.default_rng(seed)
    R = len(replicates)
    means = np.zeros((R, boot * R))  # means[r, k]: replicate r's pairs, resampled the k-th time
    for r, pairs in enumerate(replicates):
        n = len(pairs)
        for _, g in pairs.groupby("setting", sort=True):
            ds = (g["after"] - g["before"]).to_numpy()
            means[r] += ds[rng.integers(0, len(ds), size=(boot * R, len(ds)))].sum(1) / n
    drawn = rng.integers(0, R, size=(boot, R))
    slot = np.arange(boot * R).reshape(boot, R)
    total = means[drawn, slot].mean(1)
    lo, hi = np.quantile(total, [(1 - level) / 2, 1 - (1 - level) / 2])
    per = [float((p["after"] - p["before"]).mean()) for p in replicates]
    return {"diff": float(np.mean(per)), "ci_low": float(lo), "ci_high": float(hi), "replicates": R,
            "per_replicate": per, "n": int(sum(len(p) for p in replicates))}
