"""`bench.learnable`: bad arguments are refused, naming the flag, before any rollout or training."""
from __future__ import annotations

import pytest

from bench import learnable


@pytest.mark.parametrize("args, flag", [
    (["--setting", "stack_nowhere", "--datasets", "x.npz"], "--setting"),
    (["--setting", "stack_nominal", "--datasets", "/nonexistent/*.npz"], "--datasets"),
    (["--setting", "stack_nominal", "--datasets", __file__, "--alphas", "0,1.5"], "--alphas"),
    (["--setting", "stack_nominal", "--datasets", __file__, "--alphas", "a"], "--alphas"),
    (["--setting", "stack_nominal", "--datasets", __file__, "--steps", "0"], "--steps"),
])
def test_bad_arguments_are_refused_before_anything_runs(args, flag, capsys):
    with pytest.raises(SystemExit):
        learnable.main(args)
    assert flag in capsys.readouterr().err
