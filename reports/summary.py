"""What a flow run shows in Prefect: the before/after table of a round and the markdown summary.

The flow layer (flows/mlflow_log.py, flows/report.py) only calls these; the HTML report (`python -m reports`) is
reports/html.py.
"""
from __future__ import annotations

import pandas as pd

from sentinel import forgetting
from sentinel import verdict as verdict_
from sentinel.boundary import SettingResult


def _ci(r: SettingResult | None) -> str:
    return "" if r is None else f"[{r.ci[0]:.2f}, {r.ci[1]:.2f}]"


def before_after_table(before: list[SettingResult], after: list[SettingResult], boundary: list[str],
                       online_results: list[SettingResult] | None = None) -> pd.DataFrame:
    """One row per setting: SR and Wilson 95% CI before and after the round (and of the unfused
    online adapter where it was measured), as logged to `evaluation/before_after.json`."""
    online = {r.setting: r for r in online_results or []}
    return pd.DataFrame([{
        "setting": b.setting, "boundary": b.setting in boundary,
        "sr_before": b.sr, "ci_before": _ci(b), "sr_after": a.sr, "ci_after": _ci(a), "episodes": a.episodes,
        "delta": a.sr - b.sr,
        "sr_online_unfused": online[b.setting].sr if b.setting in online else None,
        "ci_online_unfused": _ci(online.get(b.setting))} for b, a in zip(before, after)])


def fusion_check(online: list[SettingResult], after: list[SettingResult]) -> dict:
    """What the fusion kept of the round's training: the candidate (fused) against the unfused online
    model W_deploy + Delta W_online, paired per episode on the seeds both ran (all of the online
    model's, the first of the candidate's), pooled over the settings the online model was measured
    on (the round's boundary). `diff` < 0: the fusion gave back part of what the round learned."""
    return verdict_.compare(verdict_.pair(online, after, [r.setting for r in online]), "fusion").as_dict()


def summary_markdown(cfg, outcomes: list[dict], matrix: pd.DataFrame,
                     history: dict[int, list[str]], version: str) -> str:
    lines = [f"# SECL: {len(outcomes)} round(s), profile `{cfg.profile}`",
             f"Deployed: `{cfg.tracking.model_name}` v{version} (alias `{cfg.tracking.alias}`)", ""]
    for o in outcomes:
        lines.append(f"## Round {o['round']}: {o['status']}")
        lines.append(o["reason"])
        for scope, v in (o.get("verdict") or {}).items():
            lines += ["", f"Paired verdict, {scope} ({v['settings']} settings, {v['n']} held-out episode pairs): "
                      f"{v['diff']:+.3f}, 95% CI [{v['ci_low']:+.3f}, {v['ci_high']:+.3f}], "
                      f"McNemar p = {v['p_value']:.3g}"]
        if f := o.get("fusion_vs_online"):
            lines += ["", f"The fused candidate against the unfused online adapter ({f['n']} paired boundary "
                      f"episodes): {f['diff']:+.3f}, 95% CI [{f['ci_low']:+.3f}, {f['ci_high']:+.3f}]"]
        rows = [r for r in o.get("before_after", []) if r["boundary"]]
        if rows:
            lines += ["", "| boundary setting | SR before | 95% CI | SR after fusion | 95% CI | "
                      "online adapter, unfused |",
                      "|---|---|---|---|---|---|"]
            lines += [f"| {r['setting']} | {r['sr_before']:.2f} | {r['ci_before']} | {r['sr_after']:.2f} | "
                      f"{r['ci_after']} | " + ("" if r["sr_online_unfused"] is None else
                                              f"{r['sr_online_unfused']:.2f} {r['ci_online_unfused']}") + " |"
                      for r in rows]
        lines.append("")
    lines += ["## Round x setting success rate", "", markdown_summary(matrix, history)]
    return "\n".join(lines)


def markdown_summary(matrix: pd.DataFrame, boundary: dict[int, list[str]] | None = None) -> str:
    """Markdown tables: the matrix and the per-round forgetting metrics."""
    lines = ["| round | " + " | ".join(matrix.columns) + " |",
             "|---|" + "---|" * matrix.shape[1]]
    for r, row in matrix.iterrows():
        cells = []
        for s, v in row.items():
            mark = "*" if boundary and s in boundary.get(int(r), []) else ""
            cells.append("" if pd.isna(v) else f"{v:.2f}{mark}")
        lines.append(f"| {r} | " + " | ".join(cells) + " |")
    metrics = forgetting.round_metrics(matrix)
    lines += ["", "| round | mean SR | mean forgetting | max forgetting | BWT vs round 0 |", "|---|---|---|---|---|"]
    for r, m in metrics.iterrows():
        lines.append(f"| {r} | {m.mean_sr:.3f} | {m.mean_forgetting:.3f} | {m.max_forgetting:.3f} | {m.bwt:+.3f} |")
    if boundary:
        lines += ["", "`*` = boundary setting selected in that round (SR measured before its training)."]
    return "\n".join(lines)
