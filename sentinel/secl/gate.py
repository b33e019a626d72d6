"""The round's verdict and the promotion gate.

`judge`: the candidate paired with the deployed model on identical held-out starts (setting,
seed): exact McNemar and a stratified paired bootstrap per setting, pooled over the boundary
settings and over the settings the deployed model had mastered (sentinel/verdict.py).
The gate, on the mastered settings: a sequential non-inferiority test
(sentinel/noninferiority.py) whose first look is the evaluation's pairs; while it is undecided
`extend` adds `gate.batch` more episodes of each mastered setting for both models, on the seeds
right after the evaluation's, until it decides or reaches `gate.max_pairs`. Per task family
(`family_verdicts`, every evaluated setting of the family pooled, Bonferroni over the families): with
`gate.families: harm`, a family whose interval lies wholly below 0. On the boundary: `gate.boundary`
on the pooled interval. `decide` is the pure rule on the counts and the pooled rows.
"""
from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import pandas as pd

from sentinel import verdict
from sentinel.boundary import SettingResult
from sentinel.config import GateConfig, LoopConfig
from sentinel.noninferiority import Decision as TestDecision
from sentinel.noninferiority import NonInferiorityRule
from sentinel.secl.log import RoundLog

# extend([before, after], names, episodes) -> [before, after]: `episodes` more of each named setting
# for both models, merged into the results so far
Extend = Callable[[list[list[SettingResult]], list[str], int], list[list[SettingResult]]]


@dataclass(frozen=True)
class Decision:
    promote: bool
    reason: str
    test: TestDecision | None = None   # the mastered settings' test (None: no mastered setting)


@dataclass
class Judgement:
    promote: bool
    reason: str
    table: pd.DataFrame
    test: TestDecision | None = None
    before: list[SettingResult] | None = None   # the results the verdict rests on, extensions included
    after: list[SettingResult] | None = None
    families: list[dict] | None = None           # `family_verdicts` rows (Verdict.as_dict), when families were given


def rule(gate: GateConfig) -> NonInferiorityRule:
    return NonInferiorityRule(delta=gate.delta, alpha=gate.alpha, beta=gate.beta, min_pairs=gate.min_pairs,
                              max_pairs=gate.max_pairs, cap_split=gate.cap_split)


def mastered_settings(before: list[SettingResult], boundary: list[str], gate: GateConfig) -> list[str]:
    """The settings, outside the boundary, whose deployed held-out SR is at least `gate.mastered`."""
    return [r.setting for r in before if r.sr >= gate.mastered and r.setting not in boundary]


def family_verdicts(pairs: pd.DataFrame, families: dict[str, str], gate: GateConfig,
                    boot: int = 10_000) -> list[verdict.Verdict]:
    """Per task family (`families`: setting -> family), the pooled paired change over its settings in
    `pairs` (`verdict.pair`), at level 1 - `gate.family_alpha` / F for the F families present, so that
    all F intervals cover their true changes together with probability at least 1 - family_alpha."""
    fam = pairs["setting"].map(families)
    if fam.isna().any():
        raise ValueError(f"family_verdicts: no family for setting(s) {sorted(set(pairs['setting'][fam.isna()]))}")
    names = sorted(fam.unique())
    level = 1 - gate.family_alpha / max(len(names), 1)
    return [verdict.compare(pairs[fam == f], str(f), boot, level=level) for f in names]


def harmed(families: list[dict], gate: GateConfig) -> str | None:
    """`gate.families: harm`: the families (`family_verdicts` rows) whose interval lies wholly below
    0, described; None when none does or the rule is off."""
    if gate.families == "none" or not families:
        return None
    lost = [f for f in families if f["n"] and f["ci_high"] < 0]
    if not lost:
        return None
    level = 100 * (1 - gate.family_alpha / len(families))
    text = "; ".join(f"{f['scope']} {f['diff']:+.3f} ({f['settings']} settings, {f['n']} pairs, {f['gained']} gained / "
                     f"{f['lost']} lost, {level:.4g}% CI [{f['ci_low']:+.3f}, {f['ci_high']:+.3f}])" for f in lost)
    return (f"rejected: a task family lost ({text}); intervals Bonferroni over {len(families)} families, "
            f"family_alpha {gate.family_alpha:g}, gate.families 'harm'")


def decide(test: TestDecision | None, pooled: dict[str, dict], gate: GateConfig,
           families: list[dict] | None = None) -> Decision:
    """The promotion gate: the mastered settings' test (`test`, None when none is mastered), the task
    families' rows (`family_verdicts`, with `gate.families: harm`) and the boundary's requirement on
    its pooled row (`verdict.pooled`)."""
    if not gate.enabled:
        return Decision(True, "gate disabled", test)
    rule_ = rule(gate)
    if test is not None and test.outcome is None:
        raise ValueError("gate.decide: the mastered settings' test is still undecided")
    if test is not None and test.outcome == "reject":
        m = pooled.get("mastered")
        ci = f"; paired 95% CI of the change [{m['ci_low']:+.3f}, {m['ci_high']:+.3f}]" if m else ""
        return Decision(False, f"rejected by the {rule_.describe(test)}{ci}", test)
    if (lost := harmed(families or [], gate)) is not None:
        return Decision(False, lost, test)
    b = pooled.get("boundary")
    need = {"none": None, "noninferior": -gate.delta, "superior": 0.0}[gate.boundary]
    if need is not None and b is not None and not b["ci_low"] > need:
        return Decision(False, f"the boundary's change {b['diff']:+.3f} (paired, {b['n']} episodes, 95% CI "
                        f"[{b['ci_low']:+.3f}, {b['ci_high']:+.3f}]) is not {gate.boundary} (lower end must be "
                        f"above {need:+.3f}, gate.boundary)", test)
    kept = f"kept by the {rule_.describe(test)}" if test is not None else "no mastered setting to keep"
    return Decision(True, f"promoted: mastered settings {kept}", test)


def judge(before: list[SettingResult], after: list[SettingResult], boundary: list[str], cfg: LoopConfig,
          log: RoundLog, model_uri: str | None = None, extend: Extend | None = None,
          families: dict[str, str] | None = None) -> Judgement:
    """The mastered settings' sequential test (extending both models' results through `extend`
    while it is undecided; without `extend` the pairs at hand are final), the paired verdict table
    on everything evaluated, given to `log`, the per-family rows (`families`: setting -> task
    family; needed by `gate.families: harm`), and the gate's decision."""
    if cfg.gate.families != "none" and families is None:
        raise ValueError(f"gate.judge: gate.families {cfg.gate.families!r} needs the settings' families")
    mastered = mastered_settings(before, boundary, cfg.gate)
    test, rule_ = None, rule(cfg.gate)
    while mastered and cfg.gate.enabled:
        wins, losses, n = verdict.discordant(verdict.pair(before, after, mastered))
        need = max(rule_.min_pairs - n, len(mastered) * cfg.gate.batch)
        per = min(math.ceil(need / len(mastered)), (rule_.max_pairs - n) // len(mastered))
        # no more episodes to be had (no `extend`, or the cap): the point estimate settles what is open
        test = rule_.decide(wins, losses, n, final=extend is None or per < 1)
        if test.outcome is not None:
            break
        before, after = extend([before, after], mastered, per)
    pairs = verdict.pair(before, after)
    table = verdict.verdict_table(pairs, {"boundary": boundary, "mastered": mastered}, cfg.verdict.bootstrap)
    pooled = verdict.pooled(table)
    log.verdict(before, after, table, pooled, model_uri)
    fams = None if families is None else [v.as_dict() for v in family_verdicts(pairs, families, cfg.gate,
                                                                                  cfg.verdict.bootstrap)]
    d = decide(test, pooled, cfg.gate, fams)
    log.gate(d.promote, d.reason, test and test.as_dict(), fams)
    return Judgement(d.promote, d.reason, table, test, before, after, fams)
