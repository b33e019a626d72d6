"""bench.fusion: the fused candidate against the unfused online model, read back from a store."""
from __future__ import annotations

import pandas as pd
import pytest

from bench import fusion


def episodes(model, setting, successes):
    return pd.DataFrame({"model": model, "setting": setting, "seed": range(len(successes)), "namespace": "dev",
                         "success": [bool(s) for s in successes], "steps": 10, "reasoning": 0.0})


def round_tables():
    """A round: 2 boundary settings (6 and 4 candidate seeds, the online model ran the first 4 and 2)."""
    ev = pd.concat([episodes("v1", "a", [0, 0, 1, 0, 1, 0]), episodes("candidate", "a", [1, 0, 1, 1, 1, 1]),
                    episodes("v1", "b", [0, 1, 0, 0]), episodes("candidate", "b", [1, 1, 0, 0])], ignore_index=True)
    on = pd.concat([episodes("online", "a", [1, 1, 1, 1]), episodes("online", "b", [0, 1])], ignore_index=True)
    metrics = {"online_sr/a": 1.0, "online_sr_episodes/a": 4, "online_sr/b": 0.5, "online_sr_episodes/b": 2}
    return metrics, ev, on


def test_round_pairs_keep_the_online_seeds_and_the_counts_agree_with_the_paired_outcomes():
    metrics, ev, on = round_tables()
    paired = fusion.round_pairs(metrics, ev, on)
    assert len(paired) == 6 and list(paired.groupby("setting").size()) == [4, 2]
    row = fusion.summarise("x", "round-1", "finished", paired, None)
    # fused: a 1,0,1,1 + b 1,1 = 5 of 6; online 4 + 1 = 5 of 6; before 1 + 1 = 2 of 6
    assert (row["sr_fused"], row["sr_online"], row["sr_before"]) == pytest.approx((5 / 6, 5 / 6, 2 / 6))
    assert row["paired"] and row["fused_minus_online"] == pytest.approx(0)
    assert row["ci_low"] <= 0 <= row["ci_high"]
    counts = fusion.round_pairs(metrics, ev, None)  # an older round: the online model's counts only
    assert counts[["setting", "seed", "fused", "before"]].equals(paired[["setting", "seed", "fused", "before"]])
    unpaired = fusion.summarise("x", "round-1", "finished", counts, 5)
    assert unpaired["sr_online"] == row["sr_online"] and unpaired["ci_low"] is None and not unpaired["paired"]


def test_a_store_is_read_per_round_and_pooled_per_lineage(tmp_path):
    from mlflow.tracking import MlflowClient

    metrics, ev, on = round_tables()
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("bench-secl", artifact_location=str(tmp_path / "artifacts"))
    for name, online in (("round-1", on), ("round-2", None)):
        run = client.create_run(exp, tags={"secl.kind": "round", "secl.variant": "default", "mlflow.runName": name,
                                           "secl.status": "finished"})
        for k, v in metrics.items():
            client.log_metric(run.info.run_id, k, v)
        client.log_table(run.info.run_id, ev, "evaluation/episodes.json")
        if online is not None:
            client.log_table(run.info.run_id, online, "evaluation/online_episodes.json")
    out = fusion.main(["--work", str(tmp_path), "--write", str(tmp_path / "page.md")])
    page = (tmp_path / "page.md").read_text()
    assert "- **command**: python -m bench.fusion --work" in page and "| default | 2 rounds |" in page
    assert [r["paired"] for r in out["rounds"]] == [True, False]
    (pooled,) = out["lineages"]
    assert pooled["n"] == 12 and pooled["round"] == "2 rounds" and not pooled["paired"]
    assert pooled["sr_online"] == pytest.approx(10 / 12)
    with pytest.raises(SystemExit):
        fusion.main(["--work", str(tmp_path), "--lineage", "nope"])
