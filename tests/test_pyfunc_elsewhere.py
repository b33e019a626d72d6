"""A registered policy loads and predicts where this repository is not installed: the logged
pyfunc model carries the packages its code imports (sentinel/, envs/ as MLflow `code_paths`), its
signature and explicit pip requirements.

"Elsewhere" is a fresh interpreter in a temporary directory that cannot import the repository's
packages. The repository is pip-installed in editable mode into the venv: a `.pth` file in
site-packages installs setuptools' editable finder at startup, so even `python -I` (no
PYTHONPATH, no script directory or cwd on sys.path) finds `sentinel`. The interpreter therefore
runs with `-I -S` (no `site` at all, so no `.pth` file runs) and puts the venv's site-packages
folders on sys.path by hand: the third-party packages are there, the editable finder is not. The
child prints whether it can find `sentinel` & co before it loads the model; the test checks that
it could not, and that the `sentinel` which ran the model came from the model's own code/ folder.
"""
from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
import sysconfig
from pathlib import Path

import mlflow
import numpy as np
import pandas as pd
from mlflow.tracking import MlflowClient

from envs.families import INSTRUCTIONS
from sentinel import pyfunc, roundlog, tracking

CKPT = Path(__file__).resolve().parent / "data" / "smoke_policy"
REPO_PACKAGES = ("sentinel", "envs", "flows", "reports", "bench")

CHILD = rf"""
import importlib.util, json, pickle, sys
site_dirs, tracking_uri, model_uri, frame_path, out_path = json.loads(sys.argv[1])
sys.path.extend(site_dirs)  # third-party packages, without running site-packages' .pth files
print("FIND_SPEC " + json.dumps({{p: importlib.util.find_spec(p) is not None for p in {REPO_PACKAGES!r}}}), flush=True)
import mlflow
mlflow.set_tracking_uri(tracking_uri)
mlflow.set_registry_uri(tracking_uri)
model = mlflow.pyfunc.load_model(model_uri)
with open(frame_path, "rb") as f:
    frame = pickle.load(f)
out = model.predict(frame, params={{"seed": 3}})
with open(out_path, "wb") as f:
    pickle.dump(out, f)
print("SENTINEL_FROM " + sys.modules["sentinel"].__file__, flush=True)
"""


def example() -> pd.DataFrame:
    """Two policy calls: an episode's first (empty memory) and one with a thought memory."""
    return pd.DataFrame({
        "state": [np.zeros(32, np.float32), np.linspace(-1, 1, 32, dtype=np.float32)],
        "instruction": [INSTRUCTIONS["pick_cube"], INSTRUCTIONS["push_cube"]],
        "memory": ["", "plan : push the cube ; now : approach"],
    })


def test_registered_policy_loads_and_predicts_without_the_repository(tmp_path, monkeypatch, sqlite_uri):
    uri = sqlite_uri(tmp_path, "m.db")
    client = MlflowClient(uri, uri)
    exp = client.create_experiment("elsewhere", artifact_location=str(tmp_path / "artifacts"))
    run_id = client.create_run(exp).info.run_id
    previous = mlflow.get_tracking_uri(), mlflow.get_registry_uri()
    monkeypatch.setattr(sys, "path", list(sys.path))  # load_model below prepends the model's code/ folder
    try:
        mlflow.set_tracking_uri(uri)
        mlflow.set_registry_uri(uri)
        model_uri = tracking.log_policy(run_id, CKPT)
        mv = tracking.register(client, "pol", model_uri, "pol:v1", {"round": "0"}, run_id)
        again = tracking.register(client, "pol", model_uri, "pol:v1", {"round": "0"}, run_id)
        assert str(again.version) == str(mv.version) == "1"  # registration stays idempotent
        mid = tracking.logged_model_id(client, model_uri)  # what register passes as the version's model_id
        assert mid == roundlog.model_id(model_uri) and client.get_logged_model(mid).source_run_id == run_id
        registered = f"models:/pol/{mv.version}"

        local = Path(mlflow.artifacts.download_artifacts(registered, dst_path=str(tmp_path / "model")))
        shipped = {p.relative_to(local / "code").parts[0] for p in (local / "code").rglob("*")}
        assert shipped == {"sentinel", "envs"}  # only the packages the model imports: no flows/, tests/, data
        assert not list((local / "code").rglob("__pycache__"))
        reqs = (local / "requirements.txt").read_text().split()
        assert {r.split("==")[0] for r in reqs} >= {"torch", "peft", "safetensors", "pydantic", "mlflow"}

        model = mlflow.pyfunc.load_model(registered)
        assert model.metadata.signature == pyfunc.signature()
        expected = model.predict(example(), params={"seed": 3})
    finally:
        mlflow.set_tracking_uri(previous[0])
        mlflow.set_registry_uri(previous[1])

    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "MLFLOW_TRACKING", "MLFLOW_REGISTRY"))}
    # the editable install is what this guards against: a plain isolated interpreter still finds the repo
    plain = subprocess.run([sys.executable, "-I", "-c",
                            "import importlib.util; print(importlib.util.find_spec('sentinel') is not None)"],
                           cwd=elsewhere, env=env, capture_output=True, text=True, timeout=60)
    assert plain.stdout.strip() == "True", plain.stderr

    frame_path, out_path = elsewhere / "frame.pkl", elsewhere / "out.pkl"
    frame_path.write_bytes(pickle.dumps(example()))
    paths = sysconfig.get_paths()
    site_dirs = list(dict.fromkeys([paths["purelib"], paths["platlib"]]))
    args = json.dumps([site_dirs, uri, registered, str(frame_path), str(out_path)])
    child = subprocess.run([sys.executable, "-I", "-S", "-c", CHILD, args], cwd=elsewhere, env=env,
                           capture_output=True, text=True, timeout=180)
    assert child.returncode == 0, child.stdout[-2000:] + child.stderr[-4000:]
    lines = {line.split(" ", 1)[0]: line.split(" ", 1)[1] for line in child.stdout.splitlines()
             if line.startswith(("FIND_SPEC ", "SENTINEL_FROM "))}
    assert json.loads(lines["FIND_SPEC"]) == {p: False for p in REPO_PACKAGES}  # before loading: no repository
    repo = Path(__file__).resolve().parents[1]
    ran_from = Path(lines["SENTINEL_FROM"]).resolve()
    assert not ran_from.is_relative_to(repo) and ran_from.parent.parent.name == "code"  # the model's own copy

    got = pickle.loads(out_path.read_bytes())
    assert list(got.columns) == list(expected.columns) == ["actions", "status", "thought", "memory"]
    np.testing.assert_allclose(np.stack(got["actions"]), np.stack(expected["actions"]), rtol=0, atol=1e-6)
    for col in ("status", "thought", "memory"):
        assert got[col].tolist() == expected[col].tolist()
