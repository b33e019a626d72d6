"""Paired verdicts: exact McNemar, stratified paired bootstrap, pairing by (setting, seed)."""
import numpy as np
import pandas as pd
import pytest

from sentinel.boundary import Episode, SettingResult
from sentinel.verdict import compare, mcnemar_exact, outcomes_table, pair, per_setting, verdict_table


def result(name, successes, seed0=0):
    eps = [Episode(seed=seed0 + i, success=bool(s), steps=10) for i, s in enumerate(successes)]
    return SettingResult(setting=name, successes=sum(map(bool, successes)), episodes=len(eps), outcomes=eps)


@pytest.mark.parametrize("gained,lost,p", [(40, 16, 0.002), (31, 14, 0.016), (6, 8, 0.79)])
def test_mcnemar_matches_the_figures_in_the_issue(gained, lost, p):
    assert mcnemar_exact(gained, lost) == pytest.approx(p, abs=0.0006 if p < 0.1 else 0.01)


def test_mcnemar_is_symmetric_and_one_for_balanced_splits():
    assert mcnemar_exact(3, 9) == mcnemar_exact(9, 3)
    assert mcnemar_exact(5, 5) == 1.0 and mcnemar_exact(0, 0) == 1.0
    assert mcnemar_exact(0, 6) == pytest.approx(2 / 2 ** 6)
    with pytest.raises(ValueError, match="gained=-1"):
        mcnemar_exact(-1, 2)


def test_identical_models_have_no_difference_and_a_degenerate_interval():
    a = [result("s1", [1, 0, 1, 1, 0]), result("s2", [0, 0, 1])]
    v = compare(pair(a, a))
    assert (v.diff, v.ci_low, v.ci_high, v.gained, v.lost, v.p_value) == (0, 0, 0, 0, 0, 1.0)
    assert v.n == 8 and v.discordance == 0


def test_pooled_verdict_counts_every_pair_and_its_interval_holds_the_estimate():
    rng = np.random.default_rng(1)
    before = [result(f"s{i}", rng.random(40) < 0.4) for i in range(3)]
    after = [result(f"s{i}", rng.random(40) < 0.6) for i in range(3)]
    p = pair(before, after)
    v = compare(p, boot=4000)
    assert v.n == 120 and v.settings == 3
    assert v.ci_low <= v.diff <= v.ci_high
    assert v.diff == pytest.approx(v.sr_after - v.sr_before)
    assert v.gained - v.lost == round(v.diff * v.n)
    assert [s.scope for s in per_setting(p, boot=500)] == ["s0", "s1", "s2"]


def test_a_clear_gain_has_an_interval_above_zero_and_a_small_p():
    before = [result("s", [0] * 30 + [1] * 30)]
    after = [result("s", [1] * 20 + [0] * 10 + [1] * 30)]
    v = compare(pair(before, after))
    assert v.gained == 20 and v.lost == 0 and v.ci_low > 0 and v.p_value < 1e-5


def test_pairing_joins_on_seed_and_refuses_partial_data():
    before = [result("s", [1, 0, 1], seed0=0)]
    after = [result("s", [0, 0, 1, 1], seed0=1)]      # seeds 1..4: 1 and 2 are shared
    p = pair(before, after)
    assert p["seed"].tolist() == [1, 2] and p["before"].tolist() == [0, 1] and p["after"].tolist() == [0, 0]
    with pytest.raises(ValueError, match="'t' has no after result"):
        pair(before + [result("t", [1])], after, ["s", "t"])
    with pytest.raises(ValueError, match="no per-episode outcomes"):
        pair([SettingResult(setting="s", successes=1, episodes=2)], after)


def test_verdict_table_pools_named_groups():
    before = [result("a", [0, 0, 1, 1]), result("b", [1, 1, 1, 1])]
    after = [result("a", [1, 0, 1, 1]), result("b", [1, 1, 1, 0])]
    t = verdict_table(pair(before, after), {"boundary": ["a"], "mastered": ["b"], "none": []}, boot=200)
    assert t["scope"].tolist() == ["a", "b", "boundary", "mastered"]
    assert t.loc[t.scope == "mastered", "diff"].item() == pytest.approx(-0.25)


def test_merged_results_keep_every_episode_and_refuse_overlaps():
    m = result("s", [1, 0], seed0=0).merged(result("s", [1, 1, 0], seed0=2))
    assert (m.successes, m.episodes, [e.seed for e in m.outcomes]) == (3, 5, [0, 1, 2, 3, 4])
    with pytest.raises(ValueError, match="share seeds"):
        result("s", [1, 0]).merged(result("s", [1]))
    assert list(outcomes_table([m], "v1").columns) == ["model", "setting", "seed", "namespace", "success", "steps",
                                                     "reasoning"]


def test_the_replicate_interval_is_the_stratified_one_for_one_replicate_and_widens_with_replicate_spread():
    import numpy as np
    import pandas as pd

    from sentinel.verdict import replicate_interval

    def pairs(p_after: float, seed: int) -> pd.DataFrame:
        rng = np.random.default_rng(seed)
        return pd.DataFrame({"setting": np.repeat(["a", "b"], 100), "seed": np.tile(np.arange(100), 2),
                             "before": rng.random(200) < 0.5, "after": rng.random(200) < p_after}).astype(
                                 {"before": int, "after": int})

    one = pairs(0.6, 1)
    single, ref = replicate_interval([one], boot=4000), compare(one, boot=4000)
    assert single["diff"] == pytest.approx(ref.diff)
    assert single["ci_low"] == pytest.approx(ref.ci_low, abs=0.02) and single["ci_high"] == pytest.approx(
        ref.ci_high, abs=0.02)
    alike = replicate_interval([pairs(0.6, s) for s in (1, 2, 3)], boot=4000)
    spread = replicate_interval([pairs(p, s) for p, s in ((0.4, 1), (0.6, 2), (0.8, 3))], boot=4000)
    assert alike["replicates"] == spread["replicates"] == 3 and len(spread["per_replicate"]) == 3
    assert spread["ci_low"] <= spread["diff"] <= spread["ci_high"]
    assert spread["ci_high"] - spread["ci_low"] > 1.5 * (alike["ci_high"] - alike["ci_low"])
    with pytest.raises(ValueError, match="paired episodes"):
        replicate_interval([])


def test_the_fusion_check_pairs_the_candidate_with_the_online_model_on_the_online_seeds_only():
    from reports.summary import fusion_check, summary_markdown

    online = [result("s1", [1, 1, 1, 0]), result("s2", [1, 0])]
    after = [result("s1", [1, 0, 1, 0, 1, 1]), result("s2", [0, 0, 1, 1]), result("mastered", [1, 1])]
    kept = fusion_check(online, after)
    # the candidate's seeds 4, 5 of s1 and 2, 3 of s2 (its top-up) and the setting the online model
    # did not run stay out: 6 pairs, 4 -> 2 successes
    assert (kept["n"], kept["settings"], kept["gained"], kept["lost"]) == (6, 2, 0, 2)
    assert kept["diff"] == pytest.approx(-2 / 6) and kept["ci_low"] <= kept["diff"] <= kept["ci_high"] <= 0
    with pytest.raises(ValueError, match="'s3' has no after result"):
        fusion_check([result("s3", [1])], after)

    from sentinel.config import loop_config

    outcome = {"round": 1, "status": "promoted", "reason": "r", "fusion_vs_online": kept}
    text = summary_markdown(loop_config("smoke"), [outcome], pd.DataFrame({"s1": [0.5]}), {}, "2")
    assert "unfused online adapter (6 paired boundary episodes): -0.333" in text
