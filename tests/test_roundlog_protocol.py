"""The round's logger protocol and the flow's MLflow logger agree: every method the round calls
exists on the logger with the same parameters (otherwise a mismatch shows only when a round reaches that call)."""
import inspect

import pytest

from flows.mlflow_log import MlflowRoundLog
from sentinel.secl.log import NullLog, RoundLog


def _methods(cls) -> dict[str, inspect.Signature]:
    return {name: inspect.signature(fn) for name, fn in vars(cls).items()
            if inspect.isfunction(fn) and not name.startswith("_")}


def test_the_mlflow_logger_implements_the_protocol_with_its_parameters():
    protocol, logger = _methods(RoundLog), _methods(MlflowRoundLog)
    assert protocol, "RoundLog declares no methods"
    missing = sorted(set(protocol) - set(logger))
    assert not missing, f"MlflowRoundLog lacks {missing}"
    for name, sig in protocol.items():
        assert list(sig.parameters) == list(logger[name].parameters), \
            f"{name}: protocol {sig} != MlflowRoundLog {logger[name]}"


def test_the_null_logger_answers_every_protocol_method_and_nothing_else():
    log = NullLog()
    for name in _methods(RoundLog):
        assert getattr(log, name)() is None
    with pytest.raises(AttributeError):
        _ = log.no_such_stage
