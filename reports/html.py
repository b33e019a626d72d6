"""One self-contained HTML page (figures inlined as PNG, videos as MP4) from a gathered Report."""
from __future__ import annotations

import base64
import html
import io
from datetime import datetime, timezone

import numpy as np
import pandas as pd

from reports import figures, table4
from reports.gather import Lineage, Report, RoundRun, held_out_change
from sentinel import forgetting, tracking

SECTIONS = ("Variants", "Paired against round 0", "Success rate over rounds", "Round x setting matrix",  # headings
            "Forgetting and transfer", "Boundary history", "Rounds", "Definitions")

DEFINITIONS = """
<dl class="defs">
<dt>SR<sub>k</sub>(h)</dt><dd>held-out success rate of the model deployed after round k on setting h
(round 0 = W<sub>base</sub>); intervals are Wilson 95% intervals of that measurement.</dd>
<dt>Forgetting F<sub>k</sub>(h)</dt><dd>max(0, max<sub>j&lt;k</sub> SR<sub>j</sub>(h) &minus; SR<sub>k</sub>(h)):
the drop from the best earlier round (0 at round 0).</dd>
<dt>BWT<sub>k</sub> (vs round 0)</dt><dd>mean over settings of SR<sub>k</sub>(h) &minus; SR<sub>0</sub>(h).</dd>
<dt>For a setting h first trained in round k<sub>h</sub>, with K the last round:</dt><dd>
<b>FWT</b> = SR<sub>k<sub>h</sub></sub>(h) &minus; SR<sub>0</sub>(h) (LIBERO's forward transfer, the success right
after learning h, against round 0);
<b>pre</b> = SR<sub>k<sub>h</sub>&minus;1</sub>(h) &minus; SR<sub>0</sub>(h) (Avalanche's forward transfer: what
training on other settings did to h before h was trained);
<b>NBT</b> = mean<sub>j&gt;k<sub>h</sub></sub> (SR<sub>k<sub>h</sub></sub>(h) &minus; SR<sub>j</sub>(h)) (LIBERO's
negative backward transfer; positive = forgotten; empty when h was trained in the last round);
<b>AUC</b> = mean<sub>j&ge;k<sub>h</sub></sub> SR<sub>j</sub>(h) (LIBERO's area under the success curve);
<b>BWT</b> = SR<sub>K</sub>(h) &minus; SR<sub>k<sub>h</sub></sub>(h) (Lopez-Paz and Ranzato's backward transfer).</dd>
<dt>Paired verdict</dt><dd>candidate against the deployed model on identical held-out starts: the difference in SR,
a stratified paired bootstrap 95% interval, and an exact McNemar p-value on the discordant pairs.</dd>
</dl>
"""

CSS = """
body{font-family:system-ui,-apple-system,Segoe UI,Roboto,sans-serif;margin:2rem auto;max-width:1200px;
color:#1f2328;line-height:1.45;padding:0 1rem}
h1{font-size:1.6rem}h2{border-bottom:1px solid #d0d7de;padding-bottom:.2rem;margin-top:2.2rem}
h3{margin-top:1.6rem}table{border-collapse:collapse;margin:.6rem 0;font-size:.85rem}
th,td{border:1px solid #d0d7de;padding:.25rem .5rem;text-align:right}th{background:#f6f8fa}
td.l,th.l{text-align:left}.bad{color:#b42318}.good{color:#067647}img{max-width:100%}
.status{font-weight:600}.muted{color:#656d76}dl.defs dt{font-weight:600;margin-top:.4rem}
video{max-width:380px;margin:.3rem}.videos{display:flex;flex-wrap:wrap}
.videos figure{margin:.3rem}.videos figcaption{font-size:.8rem}
"""


def _fig_png(fig) -> str:
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110, bbox_inches="tight")
    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode()


def _img(fig, alt: str) -> str:
    return f'<img src="{_fig_png(fig)}" alt="{html.escape(alt)}">'


def _f(v, fmt: str = "{:.2f}") -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return ""
    return fmt.format(v)


def _signed(v) -> str:
    if v is None or (isinstance(v, float) and np.isnan(v)):
        return ""
    cls = "good" if v > 0 else "bad" if v < 0 else ""
    return f'<span class="{cls}">{v:+.3f}</span>'


def _table(header: list[str], rows: list[list[str]], left: int = 1) -> str:
    th = "".join(f'<th class="{"l" if i < left else ""}">{h}</th>' for i, h in enumerate(header))
    body = "".join("<tr>" + "".join(f'<td class="{"l" if i < left else ""}">{c}</td>' for i, c in enumerate(r))
                   + "</tr>" for r in rows)
    return f"<table><thead><tr>{th}</tr></thead><tbody>{body}</tbody></table>"


def sr_figure(lin: Lineage):
    """SR per setting over rounds with Wilson 95% intervals: trained settings, then the others."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = lin.matrix
    trained = [s for s in forgetting.first_trained(lin.history) if s in m.columns]
    others = [s for s in m.columns if s not in trained]
    groups = [(g, t) for g, t in ((trained, "settings trained in some round"), (others, "other settings")) if g]
    fig, axes = plt.subplots(1, len(groups), figsize=(6.2 * len(groups), 3.8), squeeze=False, sharey=True)
    for ax, (group, title) in zip(axes[0], groups):
        for s in group:
            col = m[s].dropna()
            x = col.index.to_numpy()
            lo = [lin.ci.get(int(r), {}).get(s, (v, v, 0))[0] for r, v in col.items()]
            hi = [lin.ci.get(int(r), {}).get(s, (v, v, 0))[1] for r, v in col.items()]
            y = col.to_numpy()
            ax.errorbar(x, y, yerr=[np.clip(y - lo, 0, None), np.clip(np.array(hi) - y, 0, None)], marker="o",
                        ms=3, lw=1.4, capsize=2, label=s)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("round")
        ax.set_xticks(list(m.index))
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6.5, loc="center left", bbox_to_anchor=(1.0, 0.5), frameon=False)
    axes[0][0].set_ylabel("held-out success rate")
    fig.suptitle(f"{lin.model_name}: success rate per setting (95% intervals)", fontsize=11)
    fig.tight_layout()
    return fig


def _matrix_html(m: pd.DataFrame, history: dict[int, list[str]]) -> str:
    """Settings down, rounds across (grids have many settings, runs few rounds)."""
    rows = [[s, *[_f(m.at[r, s]) + ("*" if s in history.get(int(r), []) else "") for r in m.index]]
            for s in m.columns]
    return _table(["setting", *[f"round {r}" for r in m.index]], rows) + '<p class="muted">* = boundary setting ' \
        'trained in that round (the cell is the model after that round).</p>'


def _forgetting_html(lin: Lineage) -> str:
    m = lin.matrix
    per = forgetting.round_metrics(m)
    out = [_table(["round", "mean SR", "mean forgetting", "max forgetting", "BWT vs round 0"],
                  [[f"round {r}", _f(x.mean_sr, "{:.3f}"), _f(x.mean_forgetting, "{:.3f}"),
                    _f(x.max_forgetting, "{:.3f}"), _signed(x.bwt)] for r, x in per.iterrows()])]
    f = forgetting.forgetting(m)
    if len(m) > 1:
        out.append("<h4>Forgetting per setting and round</h4>")
        out.append(_table(["setting", *[f"round {r}" for r in f.index]],
                          [[s, *[_f(f.at[r, s]) for r in f.index]] for s in f.columns]))
    if lin.confirmed is not None and len(lin.confirmed):
        out.append(_confirmed_html(lin.confirmed))
    t = forgetting.transfer(m, lin.history)
    out.append("<h4>Transfer of the trained settings</h4>")
    if t.empty:
        out.append('<p class="muted">No setting has been trained yet.</p>')
    else:
        out.append(_table(["setting", "first trained", "SR round 0", "SR after", "FWT", "pre", "NBT", "AUC", "BWT"],
                          [[r.setting, str(r.first_round), _f(r.sr_round0), _f(r.sr_after), _signed(r.fwt),
                            _signed(r.pre), _f(r.nbt, "{:+.3f}"), _f(r.auc, "{:.3f}"), _signed(r.bwt)]
                           for r in t.itertuples()]))
        out.append(f"<p>Mean over trained settings: FWT {_signed(t.fwt.mean())}, NBT "
                   f"{_f(t.nbt.mean(), '{:+.3f}')}, AUC {_f(t.auc.mean(), '{:.3f}')}.</p>")
    return "".join(out)


def _confirmed_html(t: pd.DataFrame) -> str:
    """The newest `bench.forgetting` table: each setting mastered at some round, its best round's
    model against the last, paired on fresh (confirm) seeds."""
    tested = t[t["n"] > 0]
    rows = [[r.setting, str(r.best_round), _f(r.sr_best_logged), _f(r.sr_last_logged), f"{int(r.n)}",
             _f(r.sr_best), _f(r.sr_last), _signed(r.diff), f"[{r.ci_low:+.3f}, {r.ci_high:+.3f}]",
             f"{int(r.gained)} / {int(r.lost)}", _f(r.p_holm, "{:.3g}"), html.escape(str(r[-1]))]
            for r in tested.itertuples(index=False)]
    return ("<h4>Forgetting confirmed on fresh seeds</h4><p>Each setting measured at or above the mastered "
            "threshold at some round: the model of its best round against the lineage's last, paired on starts "
            "of the <code>confirm</code> seed namespace, which no decision reads (<code>python -m "
            "bench.forgetting</code>). Columns 3 and 4 are the matrix's own measures (dev seeds); the best of "
            "many noisy measures is flattered, so the matrix's forgetting overstates the loss.</p>"
            + _table(["setting", "best round", "SR best (dev)", "SR last (dev)", "pairs", "SR best", "SR last",
                      "change", "95% CI", "gained / lost", "Holm p", "class"], rows)
            + f"<p>{len(tested)} tested: " + ", ".join(f"{n} {c}" for c, n in tested["class"].value_counts().items())
            + f"; {int((t['n'] == 0).sum())} at their best in the last round.</p>")


def _boundary_html(lin: Lineage) -> str:
    m = lin.matrix
    rows = []
    last = m.index.max() if len(m) else None
    for k in sorted(lin.history):
        for s in lin.history[k]:
            before = m.at[k - 1, s] if (k - 1) in m.index and s in m.columns else None
            after = m.at[k, s] if k in m.index and s in m.columns else None
            now = m.at[last, s] if last is not None and s in m.columns else None
            rows.append([f"round {k}", s, _f(before), _f(after), _signed(after - before) if
                         before is not None and after is not None else "", _f(now)])
    if not rows:
        return '<p class="muted">No deployed round has trained on a boundary setting yet.</p>'
    return _table(["round", "setting", "SR before", "SR after", "change", f"SR now (round {last})"], rows, left=2)


def _verdict_html(v: pd.DataFrame | None) -> str:
    if v is None or v.empty:
        return ""
    rows = []
    for r in v.to_dict("records"):
        scope = f"<b>{r['scope']} (pooled, {r.get('settings', '')} settings)</b>" if r["pooled"] else r["scope"]
        rows.append([scope, str(int(r["n"])), _f(r["sr_before"], "{:.3f}"), _f(r["sr_after"], "{:.3f}"),
                     _signed(r["diff"]), f"[{r['ci_low']:+.3f}, {r['ci_high']:+.3f}]",
                     f"{int(r['gained'])} / {int(r['lost'])}", _f(r["p_value"], "{:.3g}")])
    return _table(["setting", "pairs", "SR before", "SR after", "change", "paired 95% CI", "gained / lost",
                   "McNemar p"], rows)


def _before_after_html(t: pd.DataFrame | None) -> str:
    if t is None or t.empty:
        return ""
    rows = [[r["setting"], _f(r["sr_before"]), r["ci_before"], _f(r["sr_after"]), r["ci_after"], str(r["episodes"]),
             "" if r["sr_online_unfused"] is None or pd.isna(r["sr_online_unfused"]) else
             f"{r['sr_online_unfused']:.2f} {r['ci_online_unfused']}"]
            for r in t.to_dict("records") if r["boundary"]]
    return "<h4>Boundary settings before and after</h4>" + _table(
        ["setting", "SR before", "95% CI", "SR after", "95% CI", "episodes", "online adapter, unfused"], rows)


def _videos_html(rr: RoundRun) -> str:
    if not rr.videos:
        return ""
    figs = "".join(f'<figure><video controls muted preload="auto" '
                   f'src="data:video/mp4;base64,{base64.b64encode(b).decode()}">'
                   f'</video><figcaption>{html.escape(p.split("/", 1)[-1].removesuffix(".mp4").replace("__", " · "))}'
                   "</figcaption></figure>"
                   for p, b in sorted(rr.videos.items(), key=lambda kv: (kv[0].split("__")[0], "__after" in kv[0])))
    return f'<h4>First held-out episode, before and after</h4><div class="videos">{figs}</div>'


def _tree_html(lin: Lineage) -> str:
    """The settings the frontier admitted, as a family tree under the grid settings they came from:
    each with its edit, the round that admitted it, its screening SR and its SR now."""
    kids: dict[str, list[dict]] = {}
    for a in lin.tree:
        kids.setdefault(a["parent"], []).append(a)
    now = lin.matrix.ffill().iloc[-1] if not lin.matrix.empty else pd.Series(dtype=float)
    rows: list[list[str]] = []

    def walk(name: str, depth: int) -> None:
        for a in kids.get(name, []):
            sr = now.get(a["name"])
            rows.append(["&nbsp;&nbsp;" * depth + "&#8627; " + html.escape(a["name"]), html.escape(a["parent"]),
                         html.escape(f"{a['knob']} {a['before']} -> {a['after']} ({a['direction']})"), str(a["round"]),
                         f"{a['screened_sr']:.2f} of {a['screened_episodes']}", _f(sr)])
            walk(a["name"], depth + 1)

    for root in dict.fromkeys(a["parent"] for a in lin.tree):
        if root not in {a["name"] for a in lin.tree}:
            walk(root, 0)
    picture = _img(figures.family_tree(lin.tree, {k: float(v) for k, v in now.items()},
                                       f"{lin.model_name}"), f"grid family tree, {lin.model_name}")
    return (f"<p>{len(lin.tree)} setting(s) admitted by the frontier (<code>frontier.min_settings</code>), each one "
            "knob rung from its parent (<code>envs/frontier.py</code>), screened by the sequential test on the "
            "frontier seeds.</p>"
            + picture + _table(["setting", "parent", "edit", "admitted in round", "screening SR", "SR now"], rows))


def _held_out_html(lin: Lineage) -> str:
    """SR of the held-out settings (`frontier.held_out`: never trained on, never admitted) per
    measured round, and each round's pooled change from the first (round 0, or the deployed model
    when they were turned on), paired on the same seeds."""
    steps = list(lin.held_out)
    sr = {k: t.groupby("setting")["success"].mean() for k, t in lin.held_out.items()}
    names = sorted(set().union(*(v.index for v in sr.values())))
    rows = [[html.escape(n)] + [_f(sr[k].get(n)) for k in steps] for n in names]
    rows.append(["<b>pooled</b>"] + [_f(float(lin.held_out[k]["success"].mean())) for k in steps])
    first = steps[0] if steps else 0  # the baseline: round 0, or the deployed model when they were turned on
    change = [f"<b>change from round {first}</b> (paired, 95% CI)"]
    base = lin.held_out.get(first)
    for k in steps:
        if base is None or k == first:
            change.append("")
            continue
        v = held_out_change(base, lin.held_out[k])
        change.append(f"{_signed(v.diff)} [{v.ci_low:+.3f}, {v.ci_high:+.3f}], {v.n} pairs")
    rows.append(change)
    return ("<p>Settings no round trains on or admits (<code>frontier.held_out</code>: edit chains drawn by "
            "their own seed), measured on the evaluation seeds after the rounds shown.</p>"
            + _table(["setting"] + [f"round {k}" for k in steps], rows))


def _rounds_html(lin: Lineage, run_url) -> str:
    if not lin.rounds:
        return '<p class="muted">No SECL round has run in this lineage.</p>'
    out = []
    for rr in lin.rounds:
        cls = {"finished": "good", "rejected": "bad", "failed": "bad"}.get(rr.status, "muted")
        secs = sum(rr.seconds.values())
        out.append(f'<h3>{html.escape(rr.name)} <span class="status {cls}">{html.escape(rr.status)}</span></h3>'
                   f"<p>{html.escape(rr.reason)} &middot; boundary: {html.escape(', '.join(rr.boundary) or 'none')}"
                   + (f" &middot; {secs / 60:.1f} min of stages" if secs else "")
                   + f' &middot; <a href="{run_url(rr.run_id)}">MLflow run</a></p>')
        out.append(_verdict_html(rr.verdict))
        out.append(_before_after_html(rr.before_after))
        out.append(_videos_html(rr))
    return "".join(out)


def variants_table(report: Report) -> tuple[list[str], list[list[str]]]:
    """Per lineage: pooled SR of its round-0 boundary (the settings its first round trained) at round 0 and
    now, and the pooled change on the settings it had mastered (SR >= 0.8) at round 0."""
    header = ["lineage", "variant", "deployed", "rounds deployed", "rounds run (finished / rejected / other)",
              "round-0 boundary SR: round 0 -> now", "mastered at round 0: change", "mean SR now", "BWT now"]
    rows = []
    for lin in report.lineages:
        m = lin.matrix
        if m.empty:
            rows.append([lin.model_name, lin.variant, "none", "0", "", "", "", "", ""])
            continue
        last = m.index.max()
        first = lin.history.get(min(lin.history), []) if lin.history else []
        first = [s for s in first if s in m.columns]
        mastered = [s for s in m.columns if m.at[0, s] >= 0.8 and s not in first] if 0 in m.index else []
        b0, bn = (m.loc[0, first].mean(), m.loc[last, first].mean()) if first and 0 in m.index else (None, None)
        md = (m.loc[last, mastered] - m.loc[0, mastered]).mean() if mastered else None
        counts = {s: sum(r.status == s for r in lin.rounds) for s in ("finished", "rejected")}
        other = len(lin.rounds) - sum(counts.values())
        per = forgetting.round_metrics(m).loc[last]
        rows.append([lin.model_name, lin.variant, f"v{lin.version}", str(int(last)),
                     f"{counts['finished']} / {counts['rejected']} / {other}",
                     f"{_f(b0, '{:.3f}')} -> {_f(bn, '{:.3f}')} ({len(first)} settings)" if first else "none yet",
                     f"{_signed(md)} ({len(mastered)} settings)" if mastered else "", _f(per.mean_sr, "{:.3f}"),
                     _signed(per.bwt)])
    return header, rows


def table4_html(report: Report) -> str:
    """The paper's Table 4 for this grid (reports/table4.py): rounds x lineages, paired with W_base."""
    t = table4.against_round0(report.lineages)
    if t.empty:
        return '<p class="muted">No round has per-episode outcomes yet (evaluation/episodes.json).</p>'
    rows = []
    for (lin, variant, k), g in t.groupby(["lineage", "variant", "round"], sort=False):
        cells = [lin, variant, f"round {k}"]
        for scope in ("boundary", "mastered"):
            r = g[g["scope"] == scope]
            if r.empty:
                cells += ["", ""]
                continue
            r = r.iloc[0]
            cells += [f"{r.sr:.3f} ({_signed(r['diff'])})",
                      f"[{r.ci_low:+.3f}, {r.ci_high:+.3f}], p = {r.p_value:.3g}, n = {int(r.n)}" if k else ""]
        rows.append(cells)
    b = t[t["scope"] == "boundary"]["settings"].max()
    m = t[t["scope"] == "mastered"]["settings"].max()
    return (_table(["lineage", "variant", "deployed after", f"round-0 boundary SR ({b} settings)", "paired 95% CI",
                    f"mastered at round 0 SR ({m} settings)", "paired 95% CI"], rows, left=3)
            + '<p class="muted">Each deployed model against W<sub>base</sub> on the same held-out starts, from the '
              "logged per-episode outcomes (no new simulation): the change, its stratified paired bootstrap 95% "
              "interval, the exact McNemar p and the number of pairs.</p>")


def finals_html(report: Report, run_url) -> str:
    """Each ablation's final table with the seed block it read: 'test' is the sealed block, read
    once for the final result; 'dev' is the block every default was chosen on."""
    from reports.results import final_rows

    parts = []
    for f in report.finals:
        header, rows = final_rows(f.table)
        parts.append(f'<h3><a href="{run_url(f.run_id)}">{html.escape(f.name)}</a>: {html.escape(f.block)} block'
                     f'{" (sealed)" if f.block == "test" else ""}</h3>'
                     + _table(header, [[html.escape(str(c)) for c in r] for r in rows], left=2))
    return "".join(parts)


def render(report: Report, generated: datetime | None = None) -> str:
    generated = generated or datetime.now(timezone.utc)
    base = report.tracking_uri.rstrip("/") if report.tracking_uri.startswith("http") else ""

    def run_url(run_id: str) -> str:
        return tracking.ui_url(base, report.experiment_id, run_id) if base else run_id

    parts = [f"<h1>SECL report: experiment <code>{html.escape(report.experiment)}</code></h1>",
             f'<p class="muted">Generated {generated:%Y-%m-%d %H:%M} UTC from {html.escape(report.tracking_uri)} '
             f"by <code>python -m reports</code>. {len(report.lineages)} lineage(s).</p>",
             '<h2 id="variants">Variants</h2>']
    header, rows = variants_table(report)
    parts.append(_table(header, rows, left=2))
    parts.append('<p class="muted">Point values from each lineage\'s matrix; paired intervals below.</p>')
    parts.append('<h2 id="table4">Paired against round 0</h2>' + table4_html(report))
    if report.finals:
        parts.append('<h2 id="final">Final evaluations of ablations</h2>' + finals_html(report, run_url))
    for lin in report.lineages:
        slug = html.escape(lin.model_name)
        parts.append(f'<h2 id="lineage-{slug}">Lineage <code>{slug}</code> (variant <code>'
                     f'{html.escape(lin.variant)}</code>, deployed v{lin.version})</h2>')
        if lin.lineage_run_id:
            parts.append(f'<p><a href="{run_url(lin.lineage_run_id)}">Lineage run in MLflow</a> (chart view: '
                         "<code>sr/&lt;setting&gt;</code> over rounds)</p>")
        if lin.matrix.empty:
            parts.append('<p class="muted">No deployed version yet.</p>')
        else:
            parts.append("<h3>Success rate over rounds</h3>" + _img(sr_figure(lin), f"SR over rounds, {slug}"))
            parts.append("<h3>Round x setting matrix</h3>"
                         + _img(figures.heatmap(lin.matrix, f"{lin.model_name}: success rate"), f"heatmap {slug}")
                         + _matrix_html(lin.matrix, lin.history))
            parts.append("<h3>Forgetting and transfer</h3>" + _forgetting_html(lin))
            parts.append("<h3>Boundary history</h3>" + _boundary_html(lin))
            if lin.tree:
                parts.append("<h3>Grid family tree</h3>" + _tree_html(lin))
            if lin.held_out:
                parts.append("<h3>Held-out settings</h3>" + _held_out_html(lin))
        parts.append("<h3>Rounds</h3>" + _rounds_html(lin, run_url))
    parts.append("<h2 id=\"definitions\">Definitions</h2>" + DEFINITIONS)
    body = "\n".join(parts)
    return (f"<!doctype html><html lang=\"en\"><head><meta charset=\"utf-8\"><title>SECL report: "
            f"{html.escape(report.experiment)}</title><style>{CSS}</style></head><body>{body}</body></html>")
