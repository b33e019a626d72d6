"""The results page is written from what an ablation logged (`reports/results.py`): the tables
`flows.ablation.log_ablation` writes to a real MLflow SQLite store, read back and rendered; no
number on the page comes from anywhere else."""
from __future__ import annotations

import pandas as pd
import pytest
from mlflow.tracking import MlflowClient

from flows import ablation
from reports import results
from sentinel import tracking
from sentinel.boundary import Episode, SettingResult
from sentinel.forgetting import matrix_from_rows


def res(setting: str, wins: list[int], seed0: int = 0) -> SettingResult:
    return SettingResult(setting=setting, successes=sum(wins), episodes=len(wins),
                         outcomes=[Episode(seed=seed0 + i, success=bool(w), steps=10, namespace="test")
                                   for i, w in enumerate(wins)])


def test_the_page_renders_the_logged_tables_with_their_provenance(tmp_path, sqlite_uri):
    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    client.create_experiment("e", artifact_location=str(tmp_path / "artifacts"))
    boundary, mastered = ["b1", "b2"], ["m1"]
    out_of = {"W_base": [res("b1", [0] * 10), res("b2", [1] * 4 + [0] * 6), res("m1", [1] * 10)],
              "default": [res("b1", [1] * 5 + [0] * 5), res("b2", [1] * 6 + [0] * 4), res("m1", [1] * 9 + [0])],
              "default-r1": [res("b1", [1] * 3 + [0] * 7), res("b2", [1] * 4 + [0] * 6), res("m1", [1] * 10)],
              "none": [res("b1", [0] * 10), res("b2", [1] * 4 + [0] * 6), res("m1", [1] * 10)]}
    counts = {"default": {"promoted": 3, "rejected": 1, "gave_up": False},
              "default-r1": {"promoted": 3, "rejected": 0, "gave_up": False}}
    names = ["default", "default-r1", "none"]
    table = ablation.judge_arms(out_of, names, boundary, mastered, {}, counts)
    pooled = ablation.pool_replicates(out_of, ["default", "none"], 2, boundary, mastered)
    aa = ablation.recollect_aa(out_of, ["default", "none"], 2, boundary, mastered)
    _, run_id = ablation.log_ablation(client, "e", ["default", "none"], {"default": "x", "default-r1": "y"}, boundary,
                                      mastered, table, 3, "W_base v1", final="test", results=out_of, pooled=pooled,
                                      replicates=2, retries=2, aa=aa, digest="abc123")
    out = {"arm_names": ["default", "none"], "rounds": 3, "replicates": 2, "final": "test", "retries": 2,
           "boundary": boundary, "mastered": mastered, "ablation_run_id": run_id}
    prov = results.provenance("python -m bench.secl --final test", tmp_path, "abc123", 12.5)
    page = results.write(out, client, tmp_path / "docs" / "secl.md", prov).read_text()
    assert "`python -m bench.secl --final test`" in page and "abc123" in page and "12.5 min" in page
    assert "/tmp" not in page and "outside the checkout" in page                  # no path of this machine
    assert "| default | test | +0.350 |" in page                                   # (5 + 6 - 0 - 4) / 20
    assert "| 20 | -0.100 | [" in page                                             # m1: 10 of 10 -> 9 of 10, a change
    assert "| 3 | 1 |" in page                                                     # promoted, rejected
    assert "| default | boundary | 2 | +0.250 |" in page                           # mean of +0.35 and +0.15
    assert "| default | default-r1 vs default | boundary | -0.200 |" in page        # the re-collect A/A
    assert "| b1 | boundary | 10 | 0.000 | 0.500 | 0.300 | 0.000 |" in page       # per setting, W_base first
    assert "| setting | default (2 rep.) | none (1 rep.) |" in page                 # per setting, replicates pooled
    assert "| b1 | +0.400 [" in page and "| b2 | +0.100 [" in page                 # (0.5 + 0.3) / 2, (0.2 + 0.0) / 2
    assert "| m1 |" not in page.split("change against W_base")[1].split("##")[0]  # boundary settings only
    assert "Table 4" not in page                                                   # no rounds logged in this store
    readme = tmp_path / "README.md"
    readme.write_text("# x\n\nbefore\n<!-- generated:results begin -->\nold\n<!-- generated:results end -->\nafter\n")
    results.write(out, client, tmp_path / "docs" / "secl.md", prov, readme=readme)
    quoted = readme.read_text()
    assert quoted.startswith("# x\n\nbefore\n<!-- generated:results begin -->\nFrom [secl.md](docs/secl.md) (test")
    assert "| default | test | +0.350 |" in quoted and "| default | boundary | 2 | +0.250 |" in quoted
    assert "old" not in quoted and quoted.endswith("<!-- generated:results end -->\nafter\n")
    from reports import gather, html
    report = gather.gather(client, "e", videos=False)                             # the HTML report reads it too
    assert [(f.run_id, f.block) for f in report.finals] == [(run_id, "test")]
    page = html.render(report)
    assert "test block (sealed)</h3>" in page and ">+0.350</td>" in page


def test_the_figure_draws_table4_rows(tmp_path):
    t4 = pd.DataFrame([{"variant": v, "round": k, "scope": s, "sr_round0": 0.3, "sr": 0.3 + 0.05 * k,
                        "ci_low": 0.05 * k - 0.04, "ci_high": 0.05 * k + 0.04}
                       for v in ("default", "placebo") for k in range(3) for s in ("boundary", "mastered")])
    path = results.sr_figure(t4, tmp_path / "f.png")
    assert path.stat().st_size > 10_000 and path.read_bytes()[:4] == b"\x89PNG"


def test_the_round0_groups_come_from_w_bases_measurement_not_an_arms_first_selection(tmp_path, sqlite_uri):
    """The ablation groups settings by W_base's round-0 measurement (its matrix row 0, on the dev
    block), the same for every arm and replicate: a first round whose sequential selection (on its
    own fresh starts) chose other settings changes nothing."""
    from types import SimpleNamespace

    from sentinel import forgetting, tracking

    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("e", artifact_location=str(tmp_path / "artifacts"))
    pre = client.create_run(exp, tags={"secl.kind": "pretrain"}).info.run_id
    row0 = {"low": 0.1, "edge_low": 0.2, "mid": 0.5, "edge_high": 0.8, "high": 0.9, "top": 1.0}
    tracking.log_matrix(client, pre, forgetting.matrix_from_rows({0: row0}), {})
    client.create_run(exp, tags={"secl.kind": "round", "secl.variant": "default",  # a selection draw that differs
                                 "secl.boundary": "high,low"})
    w_base = SimpleNamespace(name="base", version="1", tags={"matrix_run_id": pre})
    grid = ["top", "mid", "low", "edge_high", "high", "edge_low", "not_measured"]
    boundary, mastered = ablation.round0_groups(client, w_base, grid, 0.2, 0.8, 0.8)
    assert boundary == ["mid", "edge_high", "edge_low"]                        # the band is inclusive, grid order
    assert mastered == ["top", "high"]                                          # 0.8 sits in the band, not here
    assert not set(boundary) & set(mastered) and "not_measured" not in boundary + mastered
    with pytest.raises(tracking.TrackingError, match="matrix_run_id"):
        ablation.round0_groups(client, SimpleNamespace(name="base", version="2", tags={}), grid, 0.2, 0.8, 0.8)


def test_per_setting_changes_pool_an_arms_replicates_and_pair_on_seeds():
    """`setting_changes` pairs each replicate with W_base on the same seeds of one setting, and
    averages the replicates' changes; an arm with one replicate gets its paired interval."""
    assert [results.arm_of(m) for m in ("default", "default-r2", "action_only", "sharpen", "x-rabbit")] == \
        ["default", "default", "action_only", "sharpen", "x-rabbit"]
    rows = [{"model": m, "setting": "s", "seed": seed, "success": w}
            for m, wins in (("W_base", [0, 0, 1, 1]), ("default", [1, 1, 1, 1]), ("default-r1", [0, 1, 1, 0]),
                            ("placebo", [0, 0, 0, 1]))
            for seed, w in zip((7, 3, 5, 9), wins)]
    got = results.setting_changes(pd.DataFrame(rows), ["s"], boot=2000).set_index("arm")
    assert got.loc["default", "diff"] == pytest.approx((0.5 + 0.0) / 2) and got.loc["default", "replicates"] == 2
    assert got.loc["default", "n"] == 8
    assert got.loc["placebo", "diff"] == pytest.approx(-0.25) and got.loc["placebo", "replicates"] == 1
    assert got.loc["default", "ci_low"] <= 0.25 <= got.loc["default", "ci_high"]
    same = rows + [{**r, "model": "copy"} for r in rows if r["model"] == "W_base"]
    shuffled = pd.DataFrame(same).sample(frac=1.0, random_state=1)            # pairs by seed, not by row order:
    copy = results.setting_changes(shuffled, ["s"], boot=2000).set_index("arm").loc["copy"]
    assert (copy["diff"], copy["ci_low"], copy["ci_high"]) == (0.0, 0.0, 0.0)  # W_base against itself: no spread


def test_the_commit_line_names_folders_that_differ_from_the_commit(tmp_path):
    import subprocess

    from sentinel import codeversion

    git = lambda *a: subprocess.run(["git", "-C", str(tmp_path), *a], check=True, capture_output=True)  # noqa: E731
    git("init", "-q")
    (tmp_path / "reports").mkdir()
    (tmp_path / "reports" / "page.py").write_text("x = 1\n")
    git("add", ".")
    git("-c", "user.email=a@b", "-c", "user.name=a", "commit", "-qm", "c")
    assert not codeversion.uncommitted(("reports",), tmp_path)
    (tmp_path / "reports" / "page.py").write_text("x = 2\n")
    assert codeversion.uncommitted(("reports",), tmp_path) and not codeversion.uncommitted(("bench",), tmp_path)


def test_a_readme_without_markers_is_refused_before_anything_runs(tmp_path, monkeypatch, capsys):
    from bench import secl

    readme = tmp_path / "README.md"
    readme.write_text("no markers here\n")
    with pytest.raises(ValueError, match="generated:results begin"):
        results.splice(readme, "results", "table")
    assert readme.read_text() == "no markers here\n"                            # left as it was
    monkeypatch.setattr(secl, "check_arms", lambda *a: pytest.fail("ran past the --readme check"))
    for argv, message in ((["--readme", str(readme), "--write", "p.md"], "generated:results begin"),
                          (["--readme", str(readme)], "needs --write")):
        with pytest.raises(SystemExit):
            secl.main(argv)
        assert message in capsys.readouterr().err


def test_a_crashed_rounds_minutes_run_to_its_last_metric_not_to_when_it_was_reconciled(tmp_path, sqlite_uri,
                                                                                        monkeypatch):
    from flows import recovery

    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("e", artifact_location=str(tmp_path / "artifacts"))
    t0, minute, hour = 1_700_000_000_000, 60_000, 3_600_000
    for k, (status, end, stages) in enumerate([("finished", 12 * minute, {"measure": 300.0, "train": 400.0}),
                                               ("failed", None, {"measure": 240.0, "collect": 120.0})]):
        start = t0 + k * 6 * hour
        run = client.create_run(exp, start_time=start, tags={"secl.kind": "round", "secl.variant": "v",
                                                             "prefect.flow_run_id": f"flow-{k}"})
        client.log_param(run.info.run_id, "round", 1)
        elapsed = 0.0
        for stage, seconds in stages.items():
            elapsed += seconds
            client.log_metric(run.info.run_id, f"stage_seconds/{stage}", seconds, timestamp=start + int(1000 * elapsed))
        if end is not None:  # a promoted round's run holds the lineage's matrix
            tracking.log_matrix(client, run.info.run_id, matrix_from_rows({0: {"s": 0.5}, 1: {"s": 0.6}}))
            client.set_tag(run.info.run_id, "secl.status", status)
            client.set_terminated(run.info.run_id, "FINISHED", end_time=start + end)
    # the crashed one is still RUNNING until the next flow run finds its Prefect flow run over, hours later
    monkeypatch.setattr(recovery, "_prefect_state", lambda fid: (True, f"Prefect flow run {fid} is Crashed"))
    assert len(recovery.reconcile_mlflow(client, "e")) == 1
    rounds = results.lineage_rounds(client, exp, "v").set_index("status")
    assert rounds.loc["finished", "minutes"] == pytest.approx(12.0)  # the run's wall time
    assert rounds.loc["failed", "minutes"] == pytest.approx(6.0)     # 360 s of logged stages, not 5 h
