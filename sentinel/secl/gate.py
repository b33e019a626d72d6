"""The round's verdict and the promotion gate.

`judge`: the candidate paired with the deployed model on identical held-out starts (setting,
seed): exact McNemar and a stratified paired bootstrap per setting, pooled over the boundary
settings and over the settings the deployed model had mastered (sentinel/verdict.py).
`decide`: the gate, a pure rule on those pooled rows: promote unless the pooled paired SR of the
mastered settings dropped by more than `gate.max_drop`.
"""
from __future__ import annotations

from dataclasses import dataclass

import pandas as pd

from sentinel import verdict
from sentinel.boundary import SettingResult
from sentinel.config import GateConfig, LoopConfig
from sentinel.secl.log import RoundLog


@dataclass(frozen=True)
class Decision:
    promote: bool
    reason: str


@dataclass
class Judgement:
    promote: bool
    reason: str
    table: pd.DataFrame


def mastered_settings(before: list[SettingResult], boundary: list[str], gate: GateConfig) -> list[str]:
    """The settings, outside the boundary, whose deployed held-out SR is at least `gate.mastered`."""
    return [r.setting for r in before if r.sr >= gate.mastered and r.setting not in boundary]


def decide(pooled: dict[str, dict], gate: GateConfig) -> Decision:
    """The promotion gate on the pooled verdict rows (`verdict.pooled`: by group, each with diff,
    n, ci_low, ci_high): no mastered settings count as no drop."""
    drop = -pooled["mastered"]["diff"] if "mastered" in pooled else 0.0
    if not gate.enabled:
        return Decision(True, "gate disabled")
    if drop > gate.max_drop + 1e-12:
        m = pooled["mastered"]
        return Decision(False, f"mastered settings lost {drop:.3f} pooled (paired, {m['n']} episodes, 95% CI of the "
                        f"change [{m['ci_low']:+.3f}, {m['ci_high']:+.3f}]) > gate.max_drop {gate.max_drop}")
    return Decision(True, f"mastered settings changed by {-drop:+.3f} pooled (gate.max_drop {gate.max_drop})")


def judge(before: list[SettingResult], after: list[SettingResult], boundary: list[str], cfg: LoopConfig,
          log: RoundLog, model_uri: str | None = None) -> Judgement:
    """The paired verdict table, given to `log`, and the gate's decision on it."""
    mastered = mastered_settings(before, boundary, cfg.gate)
    table = verdict.verdict_table(verdict.pair(before, after), {"boundary": boundary, "mastered": mastered},
                                  cfg.verdict.bootstrap)
    pooled = verdict.pooled(table)
    log.verdict(before, after, table, pooled, model_uri)
    d = decide(pooled, cfg.gate)
    return Judgement(d.promote, d.reason, table)
