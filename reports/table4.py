"""The paper's Table 4 for this grid: every deployed round of every lineage against round 0, paired.

Every evaluation runs the same held-out seeds (seeds 0.. of each setting), and every round logs
both models' per-episode outcomes (`evaluation/episodes.json`). So the model deployed after round
k of any lineage pairs with W_base on identical starts without simulating anything again: W_base's
outcomes are the "before" side of the lineage's first round, round k's are the "candidate" side of
its promoted round k. Pairs are the (setting, seed) both evaluated (boundary settings of a round
get `verdict.boundary_episodes`, the others the grid's count).

Scopes: `boundary` = the round-0 boundary (by default the settings the first round trained on; an
ablation passes W_base's round-0 band, `flows.ablation.round0_groups`), `mastered` = the settings
W_base had at SR >= `mastered` outside it (or the ablation's list).
"""
from __future__ import annotations

import pandas as pd

from reports.gather import Lineage
from sentinel import verdict

COLUMNS = ["lineage", "variant", "round", "scope", "settings", "n", "sr_round0", "sr", "diff", "ci_low", "ci_high",
           "p_value", "gained", "lost"]


def base_outcomes(lin: Lineage) -> pd.DataFrame | None:
    """W_base's per-episode outcomes: the deployed side of the lineage's first round that has them."""
    for r in sorted(lin.rounds, key=lambda r: (r.round, r.attempt)):
        if r.round == 1 and r.episodes is not None and not r.episodes.empty:
            return r.episodes[r.episodes["model"] != "candidate"]
    return None


def groups(base: pd.DataFrame, boundary0: list[str], mastered: float = 0.8,
           mastered0: list[str] | None = None) -> dict[str, list[str]]:
    """The scopes' settings W_base evaluated: `boundary0`, and `mastered0` where given (an ablation's
    groups from W_base's round-0 measurement) or else those at SR >= `mastered` outside it."""
    sr = base.groupby("setting")["success"].mean()
    if mastered0 is None:
        mastered0 = [s for s in sr.index if sr[s] >= mastered and s not in boundary0]
    return {"boundary": [s for s in boundary0 if s in sr.index], "mastered": [s for s in mastered0 if s in sr.index]}


def against_round0(lineages: list[Lineage], boundary0: list[str] | None = None, mastered: float = 0.8,
                   boot: int = 2000, mastered0: list[str] | None = None) -> pd.DataFrame:
    """One row per lineage x deployed round x scope (round 0 = W_base against itself: diff 0).
    `boundary0` defaults to the first lineage's round-1 boundary, so arms share one column set."""
    rows = []
    if boundary0 is None:
        first = next((lin for lin in lineages if lin.history), None)
        boundary0 = first.history.get(min(first.history), []) if first else []
    for lin in lineages:
        base = base_outcomes(lin)
        if base is None:
            continue
        grp = groups(base, boundary0, mastered, mastered0)
        promoted = {r.round: r for r in lin.rounds if r.status == "finished" and r.episodes is not None}
        for k in [0, *sorted(promoted)]:
            side = base if k == 0 else promoted[k].episodes[promoted[k].episodes["model"] == "candidate"]
            pairs = base[["setting", "seed", "success"]].merge(side[["setting", "seed", "success"]],
                                                               on=["setting", "seed"], suffixes=("_b", "_a"))
            pairs = pairs.rename(columns={"success_b": "before", "success_a": "after"}).astype(
                {"before": int, "after": int})
            for scope, names in grp.items():
                sub = pairs[pairs["setting"].isin(names)]
                if sub.empty:
                    continue
                v = verdict.compare(sub, scope=scope, boot=boot)
                rows.append({"lineage": lin.model_name, "variant": lin.variant, "round": k, "scope": scope,
                             "settings": v.settings, "n": v.n, "sr_round0": v.sr_before, "sr": v.sr_after,
                             "diff": v.diff, "ci_low": v.ci_low, "ci_high": v.ci_high, "p_value": v.p_value,
                             "gained": v.gained, "lost": v.lost})
    return pd.DataFrame(rows, columns=COLUMNS)
