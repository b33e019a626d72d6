"""MLflow failures fail: only RESOURCE_DOES_NOT_EXIST reads as "absent"; transient HTTP errors are
retried with backoff, validation errors are not; every failure names the server and the call.

A tiny HTTP server stands in for the MLflow REST API, so each case controls exactly what the
server answers and counts the requests the client made.
"""
from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from sentinel import tracking
from sentinel.config import TrackingConfig


class FakeMlflow:
    """Answers `registered-models/get` from a script of (status, body) replies, then repeats the last."""

    def __init__(self) -> None:
        self.replies: list[tuple[int, dict]] = []
        self.calls: list[str] = []
        fake = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server's naming
                path = self.path.split("?")[0]
                if path.endswith("/experiments/search"):
                    return self._send(200, {"experiments": []})
                fake.calls.append(path)
                status, body = fake.replies.pop(0) if len(fake.replies) > 1 else fake.replies[0]
                self._send(status, body)

            do_POST = do_GET  # noqa: N815

            def _send(self, status: int, body: dict) -> None:
                data = json.dumps(body).encode()
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *a):
                pass

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.uri = f"http://127.0.0.1:{self.server.server_address[1]}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def close(self) -> None:
        self.server.shutdown()


MODEL = {"registered_model": {"name": "lineage", "aliases": [{"alias": "deployed", "version": "3"}]}}


@pytest.fixture
def fake(monkeypatch):
    # no waiting between retries in tests; the count of retries is what is checked
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "3")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR", "0")
    monkeypatch.setenv("MLFLOW_HTTP_REQUEST_BACKOFF_JITTER", "0")
    f = FakeMlflow()
    yield f
    f.close()


def connect(fake: FakeMlflow):
    return tracking.connect(TrackingConfig(tracking_uri=fake.uri, model_name="lineage"))


def test_transient_errors_are_retried_then_succeed(fake):
    fake.replies = [(503, {"error_code": "TEMPORARILY_UNAVAILABLE", "message": "busy"}),
                    (502, {}), (200, MODEL)]
    client = connect(fake)
    assert tracking.alias_version(client, "lineage", "deployed") == "3"
    assert len(fake.calls) == 3


def test_a_validation_error_is_not_retried_and_names_the_server_and_call(fake):
    fake.replies = [(400, {"error_code": "INVALID_PARAMETER_VALUE", "message": "bad name"})]
    client = connect(fake)
    with pytest.raises(tracking.MlflowCallError) as e:
        tracking.has_alias(client, TrackingConfig(tracking_uri=fake.uri, model_name="lineage"))
    assert len(fake.calls) == 1
    assert fake.uri in str(e.value) and "get_registered_model('lineage')" in str(e.value)
    assert e.value.error_code == "INVALID_PARAMETER_VALUE"


def test_only_resource_does_not_exist_means_absent(fake):
    cfg = TrackingConfig(tracking_uri=fake.uri, model_name="lineage")
    fake.replies = [(404, {"error_code": "RESOURCE_DOES_NOT_EXIST", "message": "no such model"})]
    client = connect(fake)
    assert tracking.has_alias(client, cfg) is False
    assert tracking.registered_model(client, "lineage") is None
    with pytest.raises(tracking.TrackingError, match="names no version"):
        tracking.resolve_alias(client, cfg)


def test_a_persistent_server_error_fails_instead_of_reading_as_absent(fake):
    """What used to register a duplicate or reset the lineage: a 500 read as 'no such model'."""
    cfg = TrackingConfig(tracking_uri=fake.uri, model_name="lineage")
    fake.replies = [(500, {"error_code": "INTERNAL_ERROR", "message": "database is locked"})]
    client = connect(fake)
    calls = len(fake.calls)
    with pytest.raises(tracking.MlflowCallError, match="INTERNAL_ERROR") as e:
        tracking.has_alias(client, cfg)
    assert len(fake.calls) - calls == 4  # the first try and 3 retries
    assert fake.uri in str(e.value)
    for call in (lambda: tracking.has_versions(client, "lineage"),
                 lambda: tracking.register(client, "lineage", "runs:/x/policy", "key", {}, "run")):
        with pytest.raises(tracking.MlflowCallError):
            call()


def test_an_unreachable_server_is_reported_before_any_compute():
    with pytest.raises(tracking.TrackingError, match="cannot reach the MLflow tracking server at 'http://127.0.0.1:9'"):
        tracking.connect(TrackingConfig(tracking_uri="http://127.0.0.1:9"))


def test_a_call_error_survives_pickling():
    """Dask sends a worker's exception to the flow pickled."""
    import pickle

    from mlflow.exceptions import MlflowException
    from mlflow.protos.databricks_pb2 import RESOURCE_DOES_NOT_EXIST

    e = tracking.MlflowCallError("http://mlflow:5000", "download_artifacts('models:/m/1')",
                                 MlflowException("no such model", error_code=RESOURCE_DOES_NOT_EXIST))
    back = pickle.loads(pickle.dumps(e))
    assert type(back) is tracking.MlflowCallError and str(back) == str(e)
    assert back.error_code == "RESOURCE_DOES_NOT_EXIST" and tracking.is_absent(back)
