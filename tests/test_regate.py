"""`bench.regate`: the family rule replayed on logged rounds of a real MLflow SQLite store."""
from __future__ import annotations

import pandas as pd
from mlflow.tracking import MlflowClient

from bench import regate
from envs.frontier import grid_yaml
from envs.settings import load_grid


def log_round(client, exp, round_, pick_gained, push_lost, promoted=True):
    """A finished round run as the flow logs it: both models' outcomes on 40 starts of each
    smoke-grid setting (pick: 20 of 40 deployed successes; push: 30 of 40), the grid, the gate."""
    rid = client.create_run(exp, tags={"secl.round": str(round_), "secl.variant": "main"}).info.run_id
    rows = []
    for setting, ok in (("pick_nominal", 20), ("pick_small_cube_disturbed", 20), ("push_nominal", 30)):
        before = [1] * ok + [0] * (40 - ok)
        after = list(before)
        if setting.startswith("pick"):
            after[ok:ok + pick_gained] = [1] * pick_gained
        else:
            after[:push_lost] = [0] * push_lost
        rows += [{"model": m, "setting": setting, "seed": i, "namespace": "dev", "success": bool(s), "steps": 9,
                  "reasoning": 0} for m, out in (("v1", before), ("candidate", after)) for i, s in enumerate(out)]
    client.log_table(rid, data=pd.DataFrame(rows), artifact_file="evaluation/episodes.json")
    client.log_text(rid, grid_yaml(load_grid("smoke")), "grid.yaml")
    client.log_metric(rid, "gate/promote", float(promoted))
    client.set_terminated(rid, "FINISHED")
    return rid


def test_the_replay_marks_the_promoted_round_that_bought_picks_gain_with_pushs_loss(tmp_path, sqlite_uri, capsys):
    uri = sqlite_uri(tmp_path)
    client = MlflowClient(uri)
    exp = client.create_experiment("bench-secl", artifact_location=str(tmp_path / "artifacts"))
    client.create_run(exp, tags={"secl.round": "0"})                      # W_base's round: no verdict
    harm = log_round(client, exp, 1, pick_gained=8, push_lost=12)         # push -30 points over 40 pairs
    fine = log_round(client, exp, 2, pick_gained=8, push_lost=1)
    out = regate.main(["--store", uri, "--bootstrap", "2000"])
    by = {r["run_id"]: r for r in out["rounds"]}
    assert set(by) == {harm, fine}
    assert by[harm]["family_rule_rejects"] and not by[fine]["family_rule_rejects"]
    push = next(f for f in by[harm]["families"] if f["scope"] == "push_cube")
    pick = next(f for f in by[harm]["families"] if f["scope"] == "pick_cube")
    assert push["n"] == 40 and push["lost"] == 12 and push["ci_high"] < 0
    assert pick["settings"] == 2 and pick["n"] == 80 and pick["diff"] == 0.2
    assert "promoted rounds the family rule would have rejected: 1 of 2 (main/1)" in capsys.readouterr().out
