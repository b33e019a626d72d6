"""The report's pieces on synthetic lineages (no tracking server): Table 4 pairing and the HTML."""
from __future__ import annotations

import pandas as pd
import pytest

from reports import html, table4
from reports.gather import Lineage, Report, RoundRun
from sentinel import forgetting


def episodes(model: str, outcomes: dict[str, list[int]]) -> pd.DataFrame:
    rows = [{"model": model, "setting": s, "seed": i, "success": bool(v), "steps": 10, "reasoning": 0.5}
            for s, vals in outcomes.items() for i, v in enumerate(vals)]
    return pd.DataFrame(rows)


BASE = {"b": [0] * 10 + [1] * 10, "m": [1] * 20}


def rnd(k: int, status: str, after: dict[str, list[int]] | None, before=BASE, attempt: int = 0) -> RoundRun:
    eps = None if after is None else pd.concat([episodes(f"v{k}", before), episodes("candidate", after)])
    return RoundRun(f"id{k}{attempt}", f"round-{k}", k, attempt, status, "why", ["b"] if after else [], None, None,
                    episodes=eps)


def lineage(rounds: list[RoundRun], name: str = "pol", variant: str = "main") -> Lineage:
    m = forgetting.matrix_from_rows({0: {"b": 0.5, "m": 1.0}, 1: {"b": 0.75, "m": 0.95}})
    return Lineage(name, variant, "2", m, {1: ["b"]}, {}, rounds)


def test_table4_pairs_each_deployed_round_with_round_zero_and_skips_rejected_ones():
    r1 = rnd(1, "finished", {"b": [1] * 5 + [0] * 5 + [1] * 10, "m": [1] * 19 + [0]})
    rejected = rnd(2, "rejected", {"b": [1] * 20, "m": [0] * 20})
    failed = rnd(2, "failed", None, attempt=1)
    r2 = rnd(2, "finished", {"b": [1] * 20, "m": [1] * 20}, before=BASE, attempt=2)
    t = table4.against_round0([lineage([r1, rejected, failed, r2])]).set_index(["round", "scope"])
    assert list(t.index.get_level_values(0).unique()) == [0, 1, 2]
    assert t.loc[(0, "boundary"), "diff"] == 0 and t.loc[(0, "boundary"), "n"] == 20
    assert t.loc[(1, "boundary"), "diff"] == pytest.approx(0.25) and t.loc[(1, "boundary"), "gained"] == 5
    assert t.loc[(1, "mastered"), "diff"] == pytest.approx(-0.05) and t.loc[(1, "mastered"), "lost"] == 1
    assert t.loc[(2, "boundary"), "diff"] == pytest.approx(0.5)  # the promoted attempt, not the rejected one
    assert t.loc[(1, "boundary"), "ci_low"] <= 0.25 <= t.loc[(1, "boundary"), "ci_high"]


def test_report_renders_every_section_for_single_failed_and_empty_lineages():
    lins = [lineage([rnd(1, "finished", {"b": [1] * 20, "m": [1] * 20})]),
            lineage([rnd(1, "failed", None)], "arm-failed", "plain_lora"),
            lineage([rnd(1, "empty-boundary", None)], "arm-empty", "none"),
            Lineage("arm-new", "paper", None, pd.DataFrame(), {}, {}, [])]
    page = html.render(Report("exp", "1", "http://127.0.0.1:5000", lins))
    for heading in html.SECTIONS:
        assert f">{heading}</h" in page, heading
    assert page.count('<h2 id="lineage-') == 4 and ">failed</span>" in page and ">empty-boundary</span>" in page
    assert "No deployed version yet." in page and "workflowType=machine_learning" in page
    assert page.count("<img ") == 2 * 3  # SR-over-rounds and heatmap for the 3 lineages with a matrix


def test_the_held_out_section_pairs_each_round_with_round_0():
    import pandas as pd

    from reports import html as page
    from reports.gather import Lineage

    def eps(wins: dict[str, int], n: int = 10) -> pd.DataFrame:
        return pd.DataFrame([{"setting": s, "seed": i, "success": i < w} for s, w in wins.items() for i in range(n)])

    held = {0: eps({"a__spawn_0p2": 2, "b__mass_3000": 5}), 2: eps({"a__spawn_0p2": 6, "b__mass_3000": 5})}
    lin = Lineage("m", "main", "3", pd.DataFrame(), {}, {}, [], held_out=held)
    out = page._held_out_html(lin)
    assert "round 0" in out and "round 2" in out and "a__spawn_0p2" in out
    assert "0.35" in out and "0.55" in out  # pooled: 7 of 20, then 11 of 20
    assert "+0.200" in out and "20 pairs" in out  # 4 pairs gained, none lost, of 20


def test_the_forgetting_section_shows_the_newest_confirmation():
    confirmed = pd.DataFrame([
        {"setting": "m", "best_round": 0, "last_round": 1, "sr_best_logged": 1.0, "sr_last_logged": 0.95, "n": 60,
         "sr_best": 0.983, "sr_last": 0.733, "diff": -0.25, "ci_low": -0.367, "ci_high": -0.15, "gained": 0,
         "lost": 15, "p_value": 6e-5, "p_holm": 0.001, "class": "forgot"},
        {"setting": "b", "best_round": 1, "last_round": 1, "sr_best_logged": 0.8, "sr_last_logged": 0.8, "n": 0,
         "class": "best at last round"}])
    lin = lineage([rnd(1, "finished", {"b": [1] * 20, "m": [1] * 20})])
    assert "Forgetting confirmed" not in html._forgetting_html(lin)
    lin.confirmed = confirmed
    out = html._forgetting_html(lin)
    assert "Forgetting confirmed on fresh seeds" in out and "[-0.367, -0.150]" in out and "0 / 15" in out
    assert "1 tested: 1 forgot; 1 at their best in the last round" in out


def test_the_confirmed_forgetting_table_shows_in_a_browser(tmp_path):
    """The report page with a lineage's confirmation, as a person sees it in Chromium: the table's
    heading is there, its figures are on screen, and no image is broken."""
    from playwright.sync_api import sync_playwright

    from tests import browser

    lin = lineage([rnd(1, "finished", {"b": [1] * 20, "m": [1] * 20})])
    lin.confirmed = pd.DataFrame([
        {"setting": "m", "best_round": 0, "last_round": 1, "sr_best_logged": 1.0, "sr_last_logged": 0.95, "n": 60,
         "sr_best": 0.983, "sr_last": 0.733, "diff": -0.25, "ci_low": -0.367, "ci_high": -0.15, "gained": 0,
         "lost": 15, "p_value": 6e-5, "p_holm": 0.001, "class": "forgot"}])
    path = tmp_path / "report.html"
    path.write_text(html.render(Report("exp", "1", "http://127.0.0.1:5000", [lin])))
    seen = browser.open_report(path, "report_forgetting_confirmed.png")
    assert "Forgetting confirmed on fresh seeds" in seen["headings"] and seen["broken_images"] == 0, seen
    with sync_playwright() as p:
        chrome = p.chromium.launch(executable_path=browser.chromium_path(), args=["--no-sandbox"])
        try:
            page = chrome.new_page()
            page.goto(path.resolve().as_uri(), wait_until="load")
            table = page.locator("h4:has-text('Forgetting confirmed') ~ table").first
            assert table.is_visible()
            text = table.inner_text()
            assert "[-0.367, -0.150]" in text and "0 / 15" in text and "forgot" in text, text
        finally:
            chrome.close()
