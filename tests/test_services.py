"""scripts/services.sh on its own (no flow runs; tests/test_e2e.py runs the pipeline through it):
refusing to bind beyond loopback without authentication, the servers with authentication on,
and restarts of the private PostgreSQL cluster (BACKEND=postgres).
"""
from __future__ import annotations

import base64
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
# Variables of the outer shell that would change what services.sh does.
_SCRUB = ("SECL_HOST", "SECL_CLIENT_HOST", "BACKEND", "SECL_PG_PORT", "SECL_PG_DATA", "SECL_MLFLOW_ALLOWED_HOSTS",
          "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "MLFLOW_AUTH_ADMIN_USERNAME",
          "MLFLOW_AUTH_ADMIN_PASSWORD", "MLFLOW_AUTH_CONFIG_PATH", "MLFLOW_FLASK_SERVER_SECRET_KEY",
          "PREFECT_API_AUTH_STRING", "PREFECT_SERVER_API_AUTH_STRING", "PREFECT_UI_API_URL")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def listening(port: int) -> bool:
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex(("127.0.0.1", port)) == 0


def has_initdb() -> bool:
    return any(os.access(p, os.X_OK) for p in Path("/usr/lib/postgresql").glob("*/bin/initdb"))


def state_env(state: Path, **extra: str) -> tuple[dict[str, str], dict[str, int]]:
    ports = {"prefect": free_port(), "mlflow": free_port(), "pg": free_port()}
    env = {k: v for k, v in os.environ.items() if k not in _SCRUB}
    env.pop("SECL_PROJECT_DIR", None)
    env.update(SECL_STATE=str(state), PREFECT_PORT=str(ports["prefect"]), MLFLOW_PORT=str(ports["mlflow"]),
               SECL_PG_PORT=str(ports["pg"]), PREFECT_HOME=str(state / "prefect"),
               PREFECT_API_URL=f"http://127.0.0.1:{ports['prefect']}/api",
               MLFLOW_TRACKING_URI=f"http://127.0.0.1:{ports['mlflow']}", **extra)
    return env, ports


def services(env: dict[str, str], *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    return subprocess.run(["bash", "scripts/services.sh", *args], cwd=REPO, env=env, capture_output=True,
                          text=True, timeout=timeout)


def stop_and_clean(env: dict[str, str], state: Path) -> None:
    services(env, "stop", timeout=120)
    pg_path = state / "pg.path"
    if pg_path.exists():  # the /var/tmp fallback lies outside tmp_path
        data = Path(pg_path.read_text().strip())
        if state not in data.parents:
            shutil.rmtree(data, ignore_errors=True)


def http(method: str, url: str, auth: str | None = None, body: dict | None = None) -> int:
    req = urllib.request.Request(url, method=method, data=None if body is None else json.dumps(body).encode())
    req.add_header("Content-Type", "application/json")
    if auth is not None:
        req.add_header("Authorization", "Basic " + base64.b64encode(auth.encode()).decode())
    try:
        with urllib.request.urlopen(req, timeout=30) as r:
            return r.status
    except urllib.error.HTTPError as e:
        return e.code


# --- refused before anything starts (fast) ---------------------------------------------------------

MLFLOW_AUTH = {"MLFLOW_TRACKING_USERNAME": "admin", "MLFLOW_TRACKING_PASSWORD": "a-long-enough-password"}


@pytest.mark.parametrize("extra, expected", [
    ({"SECL_HOST": "0.0.0.0"},
     ["SECL_HOST='0.0.0.0'", "MLFLOW_TRACKING_USERNAME", "MLFLOW_TRACKING_PASSWORD", "PREFECT_SERVER_API_AUTH_STRING"]),
    ({"SECL_HOST": "0.0.0.0", "BACKEND": "postgres"}, ["SECL_HOST='0.0.0.0'", "PREFECT_SERVER_API_AUTH_STRING"]),
    ({"SECL_HOST": "192.0.2.10", **MLFLOW_AUTH}, ["SECL_HOST='192.0.2.10'", "unset: PREFECT_SERVER_API_AUTH_STRING"]),
    ({"SECL_HOST": "0.0.0.0", "PREFECT_SERVER_API_AUTH_STRING": "secl:pw"},
     ["unset: MLFLOW_TRACKING_USERNAME MLFLOW_TRACKING_PASSWORD"]),
    ({"BACKEND": "mysql"}, ["BACKEND='mysql'", "sqlite, postgres"]),
    ({"MLFLOW_TRACKING_USERNAME": "admin", "MLFLOW_TRACKING_PASSWORD": "short"},
     ["MLFLOW_TRACKING_PASSWORD is 5 characters", "at least 12"]),
    ({"MLFLOW_TRACKING_USERNAME": "admin"}, ["MLFLOW_TRACKING_PASSWORD is empty"]),
    ({"PREFECT_API_AUTH_STRING": "a:b", "PREFECT_SERVER_API_AUTH_STRING": "a:c"},
     ["PREFECT_API_AUTH_STRING", "PREFECT_SERVER_API_AUTH_STRING", "differ"]),
], ids=["wildcard-no-auth", "wildcard-postgres", "address-no-prefect-auth", "wildcard-no-mlflow-auth",
        "unknown-backend", "short-password", "username-only", "auth-strings-differ"])
def test_start_refuses_before_starting_anything(tmp_path, extra, expected):
    env, ports = state_env(tmp_path, **extra)
    r = services(env, "start", timeout=60)
    out = r.stdout + r.stderr
    assert r.returncode == 2, out
    for text in expected:
        assert text in out, out
    assert "a-long-enough-password" not in out
    assert not any(listening(p) for p in ports.values())
    assert not list((tmp_path / "run").glob("*.pid")) and not list((tmp_path / "logs").glob("*"))
    assert not (tmp_path / "pg.path").exists() and not (tmp_path / "mlflow").exists()


# --- with authentication (real servers) ------------------------------------------------------------

@pytest.mark.e2e
@pytest.mark.timeout(420)
def test_wildcard_bind_with_auth_rejects_anonymous_requests(tmp_path):
    password, prefect_auth = secrets.token_urlsafe(18), f"secl:{secrets.token_urlsafe(18)}"
    env, ports = state_env(tmp_path, SECL_HOST="0.0.0.0", BACKEND="sqlite", MLFLOW_TRACKING_USERNAME="admin",
                           MLFLOW_TRACKING_PASSWORD=password, PREFECT_SERVER_API_AUTH_STRING=prefect_auth)
    mlflow, prefect = env["MLFLOW_TRACKING_URI"], env["PREFECT_API_URL"]
    try:
        r = services(env, "start")
        assert r.returncode == 0, r.stdout + r.stderr
        # Health probes (what services.sh waits on) stay open; everything else needs credentials.
        assert http("GET", f"{mlflow}/health") == 200
        assert http("GET", f"{prefect}/health") == 200
        search = f"{mlflow}/api/2.0/mlflow/experiments/search?max_results=1"
        assert http("GET", search) == 401
        assert http("GET", search, auth=f"admin:{password}x") == 401
        assert http("GET", search, auth=f"admin:{password}") == 200
        assert http("GET", search, auth=f"admin:{password}x") == 401  # the credential cache keeps no wrong password
        assert http("POST", f"{prefect}/flows/filter", body={}) == 401
        assert http("POST", f"{prefect}/flows/filter", auth="secl:wrong", body={}) == 401
        assert http("POST", f"{prefect}/flows/filter", auth=prefect_auth, body={}) == 200
        # The worker and the CLI authenticate from the environment (PREFECT_API_AUTH_STRING follows
        # PREFECT_SERVER_API_AUTH_STRING in scripts/env.sh): the worker's work pool gets created.
        w = services(env, "worker", timeout=120)
        assert w.returncode == 0, w.stdout + w.stderr
        assert http("GET", f"{prefect}/work_pools/secl-process", auth=prefect_auth) == 200
        ini = tmp_path / "mlflow" / "basic_auth.ini"
        assert ini.stat().st_mode & 0o777 == 0o600
        for text in (r.stdout + r.stderr + w.stdout + w.stderr,
                     *(p.read_text(errors="replace") for p in (tmp_path / "logs").glob("*.log"))):
            assert password not in text and prefect_auth not in text
    finally:
        stop_and_clean(env, tmp_path)
    assert not listening(ports["mlflow"]) and not listening(ports["prefect"])


# --- the private PostgreSQL cluster ----------------------------------------------------------------

@pytest.mark.e2e
@pytest.mark.timeout(420)
@pytest.mark.skipif(not has_initdb(), reason="PostgreSQL is not installed (no initdb under /usr/lib/postgresql/*/bin)")
def test_postgres_cluster_is_reused_across_restarts_and_killed_sessions(tmp_path):
    from mlflow.tracking import MlflowClient

    env, ports = state_env(tmp_path, BACKEND="postgres")
    uri = env["MLFLOW_TRACKING_URI"]
    try:
        r = services(env, "start")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "initialising a private PostgreSQL" in r.stdout
        exp_id = MlflowClient(uri, uri).create_experiment("survives-restarts")
        assert "postgres: running" in services(env, "status").stdout
        assert (tmp_path / "pg.pgpass").stat().st_mode & 0o777 == 0o600

        r = services(env, "stop")
        assert "stopped postgres" in r.stdout and not listening(ports["pg"])
        assert "postgres: stopped" in services(env, "status").stdout

        r = services(env, "start")  # a second start reuses the initialised cluster
        assert r.returncode == 0, r.stdout + r.stderr
        assert "initialising" not in r.stdout and "postgres up" in r.stdout
        assert MlflowClient(uri, uri).get_experiment_by_name("survives-restarts").experiment_id == exp_id

        # A killed session: Prefect and MLflow die, the cluster keeps running; the next start reuses it.
        for name in ("mlflow", "prefect"):
            os.killpg(int((tmp_path / "run" / f"{name}.pid").read_text()), signal.SIGKILL)
        time.sleep(1)
        moved = dict(env, SECL_PG_PORT=str(free_port()))
        r = services(moved, "start", timeout=60)  # ... but not on another port: that is reported
        assert (r.returncode == 1 and "already running" in r.stderr
                and f"SECL_PG_PORT={moved['SECL_PG_PORT']}" in r.stderr)
        r = services(env, "start")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "postgres already running" in r.stdout
        assert MlflowClient(uri, uri).get_experiment_by_name("survives-restarts").experiment_id == exp_id
    finally:
        stop_and_clean(env, tmp_path)
    assert not any(listening(p) for p in ports.values())
