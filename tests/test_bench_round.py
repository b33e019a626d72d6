"""`bench.round --order abba`: four rounds, each in its own process, combined into the means of
each kind and each order's own orchestration fraction (no round is run here)."""
from __future__ import annotations

import json

import pytest

from bench import round as bench_round


def one(role: str, round_s: float, **stages) -> dict:
    return {"role": role, "round_s": round_s, "stages_s": stages, "steal": 0.0, "cpu_s": {"workers": 1.0},
            "gate": None, "mode": "steady", **({"status": "promoted"} if role == "flow" else {})}


def test_abba_means_each_kind_and_gives_each_order_its_own_fraction():
    # a host slowing down linearly: +10 s a round; the flow costs 5 s more than the bare round
    rounds = [one("bare", 100.0, collect=60.0), one("flow", 115.0, collect=70.0),
              one("flow", 125.0, collect=74.0), one("bare", 130.0, collect=80.0, videos=2.0)]
    out = bench_round.combine(rounds)
    assert out["bare_round_s"] == 115.0 and out["round_s"] == 120.0
    assert out["orchestration_fraction"] == pytest.approx(5 / 120, abs=1e-3)   # the drift cancels
    assert out["pair_fractions"] == [round(15 / 115, 3), round(-5 / 125, 3)]   # each order alone is biased
    assert out["order"] == "bare, flow, flow, bare" and out["rounds_s"] == [100.0, 115.0, 125.0, 130.0]
    assert out["stages_bare_s"] == {"collect": 70.0, "videos": 1.0} and out["stages_flow_s"] == {"collect": 72.0}


def test_abba_runs_each_round_in_its_own_process_with_the_same_arguments(monkeypatch, capsys):
    calls, times = [], iter([100.0, 110.0, 110.0, 100.0])

    class Proc:
        def __init__(self, cmd, stdout, text):
            calls.append(cmd)
            self.returncode = 0
            role = cmd[cmd.index("--only") + 1]
            self.stdout = iter(["progress\n", json.dumps(one(role, next(times))) + "\n"])

        def wait(self):
            return self.returncode

    monkeypatch.setattr(bench_round.subprocess, "Popen", Proc)
    out = bench_round.main(["--profile", "default", "--order", "abba", "--set", "secl.alpha=0.3"])
    assert [c[c.index("--only") + 1] for c in calls] == bench_round.ABBA
    assert all(c[3:-2] == ["--profile", "default", "--set", "secl.alpha=0.3"] for c in calls), calls
    assert out["orchestration_fraction"] == pytest.approx(10 / 110, abs=1e-3) and out["profile"] == "default"
    printed = capsys.readouterr().out.splitlines()
    assert printed.count("progress") == 4 and json.loads(printed[-1])["round_s"] == 110.0
