"""The results page of an ablation, written from what it logged (`python -m bench.secl --write PAGE`).

The page and its figure come from the ablation run's MLflow tables (`flows/ablation.py`:
`ablation/final.json`, `replicates.json`, `recollect_aa.json`, `episodes.json`, `table4.json`),
never from hand-copied numbers, with what regenerates them: the command, the commit (and which of
its code folders had uncommitted changes), a digest of the loop config, the store, the machine's
cores and the invocation's wall time.

- the final evaluation per model against W_base on the final seed block (dev, confirm or the sealed test
  block), with the rounds behind it (promoted, rejected);
- per arm over its replicates: the mean change with the hierarchical interval;
- the re-collect A/A (replicate against replicate) beside the simulator A/A (`none`);
- per setting: each model's SR on the final block, and per round-0 boundary setting each arm's
  mean change over its replicates with the hierarchical interval;
- Table 4: every deployed round of every lineage against W_base on the dev seeds its rounds
  logged, and the figure `<page stem>_sr_over_rounds.png` drawn from it;
- per lineage, its rounds (`lineage_rounds`, from its round runs and its matrix): status, grid
  size, settings measured, boundary, settings the frontier admitted, settings with SR >= 0.8, the
  held-out settings' pooled SR, BWT, forgetting, what it trained on (the boundary's kept rollouts,
  the rehearsed and the replayed ones) and wall time.
"""
from __future__ import annotations

import hashlib
import json
import os
from datetime import datetime, timezone
from pathlib import Path

import pandas as pd

TABLES = ("final", "replicates", "recollect_aa", "episodes", "table4")


def config_digest(config) -> str:
    """sha256 (first 12 hex digits) of a pydantic config's JSON: the same config, the same digest."""
    return hashlib.sha256(config.model_dump_json().encode()).hexdigest()[:12]


def load_tables(client, run_id: str) -> dict[str, pd.DataFrame]:
    """The ablation run's tables by short name (an absent one is an empty frame)."""
    run = client.get_run(run_id)
    logged = {a.path for a in client.list_artifacts(run_id, "ablation")}
    out = {}
    for name in TABLES:
        path = f"ablation/{name}.json"
        out[name] = (client.load_table(run.info.experiment_id, path, run_ids=[run_id]) if path in logged
                     else pd.DataFrame())
    return out


def _ci(lo, hi) -> str:
    return f"[{lo:+.3f}, {hi:+.3f}]"


def _listed(v) -> list[float] | None:
    """A logged interval: a list, or its string form (`log_ablation` writes lists as strings)."""
    if _missing(v):
        return None
    return json.loads(v) if isinstance(v, str) else list(v)


def _missing(v) -> bool:
    return v is None or (isinstance(v, float) and pd.isna(v))


def _int(r: dict, k: str) -> str:
    return "" if _missing(r.get(k)) else f"{int(r[k])}"


def _signed(r: dict, k: str) -> str:
    return "" if _missing(r.get(k)) else f"{r[k]:+.3f}"


def markdown(header: list[str], rows: list[list]) -> str:
    """A Markdown table: the header, then one line per row of cells (already formatted)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def final_table(final: pd.DataFrame) -> str:
    return markdown(*final_rows(final))


def final_rows(final: pd.DataFrame) -> tuple[list[str], list[list[str]]]:
    """Header and formatted rows of an ablation's final table (`ablation/final.json`), for the
    results page and the HTML report."""
    rows = []
    for r in final.to_dict("records"):
        b, m = _listed(r.get("boundary_ci")), _listed(r.get("mastered_diff_ci"))
        label = r["arm"] + ("" if _missing(r.get("temperature")) else f" (W_base at T = {r['temperature']})")
        change = "" if _missing(r.get("mastered_drop")) else f"{0.0 - r['mastered_drop']:+.3f}"  # logged as a drop
        rows.append([label, r["block"], _signed(r, "boundary_gain"), _ci(*b) if b else "", _int(r, "boundary_pairs"),
                     change, _ci(*m) if m else "", _int(r, "mastered_pairs"),
                     _int(r, "promoted"), _int(r, "rejected")])
    return (["model", "block", "boundary change", "95% CI", "pairs", "mastered change", "95% CI", "pairs",
             "promoted", "rejected"], rows)


def replicates_table(pooled: pd.DataFrame) -> str:
    return markdown(["arm", "scope", "replicates", "mean change", "hierarchical 95% CI", "per replicate", "pairs"],
                    [[r["arm"], r["scope"], int(r["replicates"]), f"{r['diff']:+.3f}", _ci(r["ci_low"], r["ci_high"]),
                      ", ".join(f"{d:+.3f}" for d in _listed(r["per_replicate"])), int(r["n"])]
                     for r in pooled.to_dict("records")])


def aa_table(aa: pd.DataFrame) -> str:
    return markdown(["arm", "replicate b vs a", "scope", "change", "95% CI", "gained", "lost", "pairs"],
                    [[r["arm"], f"{r['b']} vs {r['a']}", r["scope"], f"{r['diff']:+.3f}",
                      _ci(r["ci_low"], r["ci_high"]), int(r["gained"]), int(r["lost"]), int(r["n"])]
                     for r in aa.to_dict("records")])


def per_setting_table(episodes: pd.DataFrame, boundary: list[str], mastered: list[str]) -> str:
    sr = episodes.groupby(["setting", "model"])["success"].mean().unstack("model")
    n = episodes.groupby("setting")["seed"].nunique()
    models = ["W_base", *[m for m in sr.columns if m != "W_base"]]
    order = [*boundary, *mastered, *[s for s in sr.index if s not in boundary and s not in mastered]]
    group = lambda s: "boundary" if s in boundary else "mastered" if s in mastered else ""  # noqa: E731
    return markdown(["setting", "group", "episodes", *models],
                    [[s, group(s), n[s], *(f"{sr.at[s, m]:.3f}" for m in models)] for s in order])


def arm_of(model: str) -> str:
    """The arm of a final-evaluation model: `<arm>-r<k>` is replicate k of `<arm>` (the inverse of
    `flows.ablation.replicate_name`; reports/ sits below flows/, tests/test_layers.py)."""
    head, sep, tail = model.rpartition("-r")
    return head if sep and tail.isdigit() else model


def setting_changes(episodes: pd.DataFrame, settings: list[str], boot: int = 10_000) -> pd.DataFrame:
    """Per arm (its replicates pooled, `arm_of`) and setting in `settings`: the mean
    paired change against W_base on that setting alone, with the hierarchical interval over
    replicates (`sentinel.verdict.replicate_interval`; one replicate: the paired bootstrap). One row
    per (arm, setting): arm, setting, replicates, diff, ci_low, ci_high, n (pairs over the replicates)."""
    from sentinel import verdict

    base = episodes.loc[episodes.model == "W_base", ["setting", "seed", "success"]]
    base = base.rename(columns={"success": "before"})
    paired = (episodes[(episodes.model != "W_base") & episodes.setting.isin(settings)]
              .rename(columns={"success": "after"}).merge(base, on=["setting", "seed"])
              .astype({"before": int, "after": int}))
    paired["arm"] = paired.model.map(arm_of)
    groups = dict(list(paired.groupby(["arm", "setting"])))
    rows = []
    for arm in dict.fromkeys(paired.arm):
        for s in (s for s in settings if (arm, s) in groups):
            r = verdict.replicate_interval([g for _, g in groups[arm, s].groupby("model")], boot=boot)
            rows.append({"arm": arm, "setting": s, "replicates": r["replicates"], "diff": r["diff"],
                         "ci_low": r["ci_low"], "ci_high": r["ci_high"], "n": r["n"]})
    return pd.DataFrame(rows, columns=["arm", "setting", "replicates", "diff", "ci_low", "ci_high", "n"])


def setting_changes_table(changes: pd.DataFrame) -> str:
    arms = list(dict.fromkeys(changes.arm))
    cell = {(r["arm"], r["setting"]): f"{r['diff']:+.3f} {_ci(r['ci_low'], r['ci_high'])}"
            for r in changes.to_dict("records")}
    reps = changes.groupby("arm")["replicates"].max()
    header = ["setting", *(f"{a} ({int(reps[a])} rep.)" for a in arms)]
    return markdown(header, [[s, *(cell.get((a, s), "") for a in arms)] for s in dict.fromkeys(changes.setting)])


def table4_table(t4: pd.DataFrame) -> str:
    return markdown(["lineage", "round", "scope", "pairs", "SR round 0", "SR", "change", "95% CI", "McNemar p"],
                    [[r["variant"], r["round"], r["scope"], int(r["n"]), f"{r['sr_round0']:.3f}", f"{r['sr']:.3f}",
                      f"{r['diff']:+.3f}", _ci(r["ci_low"], r["ci_high"]), f"{r['p_value']:.3g}"]
                     for r in t4.sort_values(["variant", "scope", "round"]).to_dict("records")])


def sr_figure(t4: pd.DataFrame, path: Path) -> Path:
    """Boundary and mastered SR over rounds, one line per lineage, the paired 95% interval of the
    change from round 0 drawn around it (Table 4's rows)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scopes = [s for s in ("boundary", "mastered") if s in set(t4["scope"])]
    fig, axes = plt.subplots(1, len(scopes), figsize=(5.2 * len(scopes), 3.6), squeeze=False)
    for ax, scope in zip(axes[0], scopes):
        for variant, g in t4[t4.scope == scope].groupby("variant", sort=True):
            g = g.sort_values("round")
            lo, hi = g.sr_round0 + g.ci_low, g.sr_round0 + g.ci_high
            ax.errorbar(g["round"], g["sr"], yerr=[g["sr"] - lo, hi - g["sr"]], marker="o", capsize=3, label=variant)
        ax.set_xlabel("round (deployed model after it)")
        ax.set_ylabel("pooled success rate")
        ax.set_ylim(0, 1)
        ax.set_title(f"{scope} settings (dev seeds, paired against W_base)", fontsize=9)
        ax.set_xticks(sorted(set(t4["round"])))
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def store_name(work: Path) -> str:
    """`work` relative to the working directory when inside it, else only its name (no path of this
    machine on a committed page)."""
    rel = os.path.relpath(Path(work).resolve())
    return rel if not rel.startswith("..") else Path(work).name


def command_line(prog: str, argv: list[str]) -> str:
    """`prog` and `argv` as one command, the values of `--work`, `--write` and `--readme` as `store_name` gives
    them (no path of this machine on a committed page)."""
    given = list(argv)
    return " ".join([prog, *(store_name(Path(a)) if given[i - 1:i] in (["--work"], ["--write"], ["--readme"]) else a
                             for i, a in enumerate(given))])


def provenance(command: str, work: Path, digest: str, minutes: float) -> dict[str, str]:
    """What regenerates the page (no path of this machine: the store relative to the working directory)."""
    from sentinel import codeversion

    _, v = codeversion.current()
    inside = not os.path.relpath(Path(work).resolve()).startswith("..")
    store = store_name(work) + ("" if inside else " (a --work directory outside the checkout)")
    folders = (*codeversion.CODE_DIRS, "reports", "bench")
    changed = {p.relative_to(codeversion.ROOT).parts[0] for p in codeversion.uncommitted(folders)}
    dirty = [d for d in folders if d in changed]
    return {"command": command, "date (UTC)": datetime.now(timezone.utc).strftime("%Y-%m-%d %H:%M"),
            "commit": v["git_commit"] + (f" (uncommitted changes in {', '.join(dirty)})" if dirty else ""),
            "config digest": digest, "store": f"{store}: mlflow.db (MLflow, SQLite)",
            "machine": f"{os.cpu_count()} CPU cores",
            "wall time": f"{minutes} min (this invocation; work a resumed store had already done is not in it: "
                         "the rounds' own times are in their runs and in the tables of rounds below)"}


def lineage_rounds(client, experiment_id: str, variant: str, mastered: float = 0.8) -> pd.DataFrame:
    """One row per round run of `variant` (oldest first; a retried round has a row per attempt) and
    one for round 0: `status`, `grid` (settings with a measured SR so far), `measured` (settings this
    round measured), `boundary`, `admitted`, `mastered` (settings whose last measured SR is at least
    `mastered`), `held_out` (pooled SR of the held-out settings, where measured), `bwt`,
    `mean_forgetting` and `max_forgetting` of the deployed matrix, `minutes`. Empty without round runs."""
    from sentinel import forgetting, tracking

    runs = client.search_runs([experiment_id], f"tags.`secl.kind` = 'round' and tags.`secl.variant` = '{variant}'",
                              order_by=["attributes.start_time ASC"], max_results=1000)
    if not runs:
        return pd.DataFrame()
    held: dict[int, float] = {}
    changes = held_out_changes(client, runs)
    rows = []
    for r in runs:
        # no `secl.status` yet: the round is still running (or a crash left it, which the next flow run reconciles)
        m, status = r.data.metrics, r.data.tags.get("secl.status") or r.info.status.lower()
        for h in client.get_metric_history(r.info.run_id, "held_out/sr"):
            held[int(h.step)] = h.value
        end = r.info.end_time or r.info.start_time  # a crashed round's: its last metric (flows/recovery.py)
        rows.append({"round": int(r.data.params.get("round", r.data.tags.get("secl.round", -1))), "status": status,
                     "measured": m.get("schedule/measured"), "boundary": m.get("boundary_size"),
                     "admitted": m.get("frontier/admitted"), "kept": m.get("collect/kept"),
                     "rehearsed": m.get("rehearse/kept"), "replayed": m.get("collect/replayed"),
                     "minutes": (end - r.info.start_time) / 60000,
                     "run_id": r.info.run_id, "promoted": r.data.tags.get("secl.status") == "finished"})
    last = [r for r in rows if r["promoted"]]  # by its tag: only a promoted round's run has the lineage's matrix
    matrix = tracking.load_matrix(client, last[-1]["run_id"])[0] if last else pd.DataFrame()
    out = pd.DataFrame([{"round": 0, "status": "W_base", "measured": None, "boundary": None, "admitted": None,
                         "kept": None, "rehearsed": None, "replayed": None, "minutes": None, "run_id": None,
                         "promoted": True}, *rows])
    promoted = out["promoted"]
    if not matrix.empty:
        carried = forgetting.carried(matrix)
        metrics = forgetting.round_metrics(matrix)
        per = pd.DataFrame({"grid": carried.notna().sum(axis=1), "mastered": (carried >= mastered).sum(axis=1),
                            "bwt": metrics["bwt"], "mean_forgetting": metrics["mean_forgetting"],
                            "max_forgetting": metrics["max_forgetting"]})
        for col in per.columns:
            out[col] = [per[col].get(k) if p else None for k, p in zip(out["round"], promoted)]
        if _missing(out.loc[0, "measured"]):
            out.loc[0, "measured"] = int(matrix.iloc[0].notna().sum())
    out["held_out"] = [held.get(k) if p else None for k, p in zip(out["round"], promoted)]
    out["held_out_change"] = [changes.get(k) if p else None for k, p in zip(out["round"], promoted)]
    return out.drop(columns=["run_id", "promoted"])


def held_out_changes(client, runs) -> dict[int, object]:
    """Per measured round k after the first: the held-out settings' pooled change from their first
    measurement (round 0, or when they were turned on; `verdict.compare`,
    paired on the same settings and seeds), from the round runs' `held_out/episodes_<k>.json`."""
    import tempfile

    from reports.gather import held_out_change, read_table

    tables: dict[int, pd.DataFrame] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for r in runs:
            if "held_out/sr" not in r.data.metrics:
                continue
            for f in client.list_artifacts(r.info.run_id, "held_out"):
                stem = Path(f.path).stem
                if stem.startswith("episodes_") and (t := read_table(client, r.info.run_id, f.path, tmp)) is not None:
                    tables[int(stem.split("_")[1])] = t
    first = min(tables, default=0)  # round 0, or the deployed model when the held-out settings were turned on
    base = tables.get(first)
    out = {}
    for k, t in tables.items():
        if base is not None and k != first:
            out[k] = held_out_change(base, t)
    return out


def _change(v) -> str:
    return "" if v is None or _missing(v) else f"{v.diff:+.3f} [{v.ci_low:+.3f}, {v.ci_high:+.3f}], {v.n}"


def lineage_rounds_table(rounds: pd.DataFrame) -> str:
    def cell(v, fmt="{:.0f}"):
        return "" if _missing(v) else fmt.format(v)

    rows = [[str(r["round"]), r["status"], cell(r.get("grid")), cell(r["measured"]), cell(r["boundary"]),
             cell(r["admitted"]), cell(r.get("mastered")), cell(r["held_out"], "{:.3f}"), _change(r["held_out_change"]),
             cell(r.get("bwt"), "{:+.3f}"), cell(r.get("mean_forgetting"), "{:.3f}"),
             cell(r.get("max_forgetting"), "{:.3f}"), cell(r.get("kept")), cell(r.get("rehearsed")),
             cell(r.get("replayed")), cell(r["minutes"], "{:.1f}")] for _, r in rounds.iterrows()]
    return markdown(["round", "status", "grid", "measured", "boundary", "admitted", "SR >= 0.8", "held-out SR",
                     "held-out change from its first measure (paired, 95% CI, pairs)", "BWT", "mean forgetting",
                     "max forgetting", "kept (boundary)", "rehearsed", "replayed", "minutes"], rows)


def page(out: dict, tables: dict[str, pd.DataFrame], prov: dict[str, str], figure: str | None,
         rounds: dict[str, pd.DataFrame] | None = None) -> str:
    """The Markdown page (see the module docstring)."""
    block = out["final"]
    lines = ["<!-- generated by reports/results.py from an ablation's MLflow tables; do not edit: rerun the "
             "command below -->", f"# Ablation: {', '.join(out['arm_names'])}, {out['rounds']} round(s) asked, "
             f"{out['replicates']} replicate(s), final block '{block}'", ""]
    lines += [f"- **{k}**: `{v}`" if k == "command" else f"- **{k}**: {v}" for k, v in prov.items()]
    lines += ["", f"Round-0 boundary ({len(out['boundary'])} settings): {', '.join(out['boundary']) or '(none)'}. "
              f"Mastered at round 0 ({len(out['mastered'])}): {', '.join(out['mastered']) or '(none)'}. "
              "Both groups come from W_base's own round-0 measurement on the dev block (its matrix row 0), "
              "the same for every arm and replicate; the final block groups nothing. "
              f"Arms run to {out['rounds']} promoted round(s), a rejected round retried up to {out['retries']} "
              "time(s) on fresh collection seeds; an arm whose lineage had gone further in this store is evaluated "
              "at its deployed version (the table's 'promoted' column counts its rounds). Changes are paired "
              "against W_base on the same seeds "
              "(stratified bootstrap 95% intervals; McNemar p on the discordant pairs).", "",
              f"## Final evaluation on the {block} block", "", final_table(tables["final"]), ""]
    if not tables["replicates"].empty and out["replicates"] > 1:
        lines += ["## Mean over replicates", "", "Interval: hierarchical bootstrap (replicates, then pairs within "
                  "settings).", "", replicates_table(tables["replicates"]), ""]
    if not tables["recollect_aa"].empty:
        lines += ["## Re-collect A/A", "", "Replicates of one arm against each other on the same seeds: the noise "
                  "floor of a learning round (`none` in the final table is the simulator's A/A).", "",
                  aa_table(tables["recollect_aa"]), ""]
    if not tables["episodes"].empty:
        lines += [f"## Per setting, {block} block", "", per_setting_table(tables["episodes"], out["boundary"],
                                                                          out["mastered"]), ""]
        changes = setting_changes(tables["episodes"], out["boundary"])
        if not changes.empty:
            lines += [f"## Per round-0 boundary setting, change against W_base on the {block} block", "",
                      "Each arm's replicates pooled: the mean of their paired changes on the setting alone, with the "
                      "hierarchical bootstrap interval (replicates, then pairs); one replicate: the paired bootstrap.",
                      "", setting_changes_table(changes), ""]
    if not tables["table4"].empty:
        lines += ["## Table 4: every deployed round against W_base (dev seeds of the rounds' verdicts)", ""]
        if figure:
            lines += [f"![Pooled SR over rounds per lineage, boundary and mastered settings]({figure})", ""]
        lines += [table4_table(tables["table4"]), ""]
    for variant, t in (rounds or {}).items():
        if t.empty:
            continue
        lines += [f"## Rounds of `{variant}`", "", "From its round runs and its lineage's matrix: `grid` the settings "
                  "measured so far (the frontier's admissions included), `measured` those this round measured "
                  "(`schedule.rotate`), `SR >= 0.8` the settings whose last measured SR is at least 0.8, "
                  "`held-out SR` the pooled SR of the held-out settings (`frontier.held_out`) where measured; "
                  "BWT and forgetting over every setting, a skipped cell carrying its last SR; a rejected "
                  "round's candidate has no row of the matrix; `minutes` the round run's wall time, for a failed "
                  "(crashed) round until its last logged metric.", "", lineage_rounds_table(t), ""]
    return "\n".join(lines)


def headline(out: dict, tables: dict[str, pd.DataFrame], prov: dict[str, str], page_link: str) -> str:
    """The block a README quotes from a results page: the final table and the means over
    replicates, with the page, command, commit and date they come from."""
    lines = [f"From [{Path(page_link).name}]({page_link}) ({out['final']} block), written by `{prov['command']}` "
             f"at commit {prov['commit']} on {prov['date (UTC)']} UTC:", "", final_table(tables["final"])]
    if not tables["replicates"].empty and out["replicates"] > 1:
        lines += ["", replicates_table(tables["replicates"])]
    return "\n".join(lines)


def check_markers(path: Path, name: str) -> tuple[str, str, str]:
    """(text of `path`, begin marker, end marker) if the file has exactly one `generated:NAME` block;
    otherwise a ValueError naming the file and the markers it needs."""
    begin, end = f"<!-- generated:{name} begin -->", f"<!-- generated:{name} end -->"
    try:
        doc = Path(path).read_text()
    except OSError as e:
        raise ValueError(f"{path}: cannot be read ({e.strerror})") from None
    if doc.count(begin) != 1 or doc.count(end) != 1 or doc.index(begin) > doc.index(end):
        raise ValueError(f"{path}: needs exactly one '{begin}' followed by one '{end}'")
    return doc, begin, end


def splice(path: Path, name: str, text: str) -> Path:
    """Replace what lies between `<!-- generated:NAME begin -->` and `<!-- generated:NAME end -->`
    in the file at `path` with `text` (the markers stay). Missing or repeated markers are an error
    that names them, and the file is left as it was."""
    doc, begin, end = check_markers(path, name)
    head, rest = doc.split(begin)
    path.write_text(f"{head}{begin}\n{text}\n{end}{rest.split(end, 1)[1]}")
    return path


def write(out: dict, client, dest: Path, prov: dict[str, str], readme: Path | None = None) -> Path:
    """Write the page for the ablation run `out['ablation_run_id']` to `dest` (and its figure beside it);
    with `readme`, also its headline between that file's `generated:results` markers (`splice`)."""
    tables = load_tables(client, out["ablation_run_id"])
    figure = None
    if not tables["table4"].empty:
        fig = sr_figure(tables["table4"], dest.with_name(f"{dest.stem}_sr_over_rounds.png"))
        figure = fig.name
    exp = client.get_run(out["ablation_run_id"]).info.experiment_id
    rounds = {v: lineage_rounds(client, exp, v) for v in out.get("arms", {})}
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(page(out, tables, prov, figure, rounds))
    if readme is not None:
        link = os.path.relpath(dest.resolve(), readme.resolve().parent)
        splice(readme, "results", headline(out, tables, prov, link))
    return dest
