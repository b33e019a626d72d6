"""`bench.learnable`: the collections it reads from a store, and bad arguments refused, naming the
flag, before any rollout or training."""
from __future__ import annotations

import pytest

from bench import learnable


def test_it_reads_every_rounds_collection_of_the_matching_lineages_only(tmp_path):
    for lineage, version in [("bench-default", 1), ("bench-default", 2), ("bench-default-r1", 1), ("bench-placebo", 1)]:
        d = tmp_path / "work" / lineage / f"from-v{version}"
        d.mkdir(parents=True)
        (d / "boundary_successes.npz").write_bytes(b"")
        (d / "training_set.npz").write_bytes(b"")
    found = learnable.collected_datasets(tmp_path, "bench-default*")
    assert [f.relative_to(tmp_path / "work").parts[:2] for f in found] == [
        ("bench-default", "from-v1"), ("bench-default", "from-v2"), ("bench-default-r1", "from-v1")]
    assert all(f.name == "boundary_successes.npz" for f in found)


@pytest.mark.parametrize("args, flag", [
    (["--setting", "stack_nowhere", "--work", "."], "--setting"),
    (["--setting", "stack_nominal", "--work", "/nonexistent"], "--work"),
    (["--setting", "stack_nominal", "--work", "W", "--alphas", "0,1.5"], "--alphas"),
    (["--setting", "stack_nominal", "--work", "W", "--alphas", "a"], "--alphas"),
    (["--setting", "stack_nominal", "--work", "W", "--steps", "0"], "--steps"),
])
def test_bad_arguments_are_refused_before_anything_runs(args, flag, capsys, tmp_path, monkeypatch):
    d = tmp_path / "W" / "work" / "bench-default" / "from-v1"
    d.mkdir(parents=True)
    (d / "boundary_successes.npz").write_bytes(b"")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit):
        learnable.main(args)
    assert flag in capsys.readouterr().err
