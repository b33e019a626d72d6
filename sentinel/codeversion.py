"""The version of the code that produces a result: part of every cache key, recorded on every run.

    git trees of envs/, sentinel/ and flows/  +  hash of uncommitted changes there  +  simulator and torch versions

A cached measurement, collection, EC-Gen shard or trained adapter is reused only if all of it is
unchanged: a change to the controller, the policy, a task variant, the simulator, or the flow code
that decides what a cached task is asked to do (its seed offsets, stage logic, the tasks
themselves) gives new keys, so round k+1's "before" is never round k's "after" from other code.
`CODE_DIRS` is every package whose code shapes a cached result: the tasks of flows/tasks.py run
envs/ and sentinel/ code and are submitted by flows/. reports/ and bench/ are not in it: no cached
task calls them for its result, so a commit that touches only them, a
test, the README or docs keeps every key. The commit itself is recorded on runs but is not part of
the key. Without git (an installed copy), the hash covers every source file under `CODE_DIRS`
instead.
"""
from __future__ import annotations

import hashlib
import json
import subprocess
from functools import cache
from importlib import metadata
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE_DIRS = ("envs", "sentinel", "flows")
PACKAGES = ("mani-skill", "sapien", "torch")


def _git(root: Path, *args: str) -> str | None:
    try:
        r = subprocess.run(["git", *args], cwd=root, capture_output=True, timeout=20)
    except (OSError, subprocess.SubprocessError):
        return None
    return r.stdout.decode(errors="replace") if r.returncode == 0 else None


def _package(name: str) -> str:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return "absent"


def _tree_hash(root: Path, files: list[Path]) -> str:
    h = hashlib.sha256()
    for f in sorted(files):
        h.update(str(f.relative_to(root)).encode() + b"\0")
        h.update(f.read_bytes() if f.is_file() else b"<deleted>")
        h.update(b"\0")
    return h.hexdigest()[:16]


def uncommitted(dirs: tuple[str, ...], root: Path = ROOT) -> list[Path]:
    """Source files (.py, .yaml, .yml, .json) under `dirs` that differ from HEAD, untracked and
    deleted ones included (one `git status`; empty without git)."""
    status = _git(root, "status", "--porcelain", "--untracked-files=all", "--", *dirs) or ""
    changed = [root / line[3:].split(" -> ")[-1].strip('"') for line in status.splitlines() if line.strip()]
    return [p for p in changed if p.suffix in (".py", ".yaml", ".yml", ".json") or not p.exists()]


def code_version(root: Path = ROOT) -> dict[str, str]:
    """{'git_commit', 'code_tree' (git tree ids of `CODE_DIRS` at HEAD), 'dirty' (hash of
    uncommitted changes there, or 'clean'), package versions}."""
    commit = (_git(root, "rev-parse", "HEAD") or "").strip()
    if commit:
        # one line per folder that HEAD has ("<mode> tree <id>\t<folder>"); a missing one is left out
        trees = _git(root, "ls-tree", "HEAD", "--", *CODE_DIRS) or ""
        code_tree = hashlib.sha256(trees.encode()).hexdigest()[:16] if trees.strip() else commit
        changed = uncommitted(CODE_DIRS, root)
        dirty = _tree_hash(root, changed) if changed else "clean"
    else:
        commit = code_tree = "none"
        dirty = _tree_hash(root, [p for d in CODE_DIRS for p in (root / d).rglob("*")
                                  if p.suffix in (".py", ".yaml", ".yml") and "__pycache__" not in p.parts])
    return {"git_commit": commit, "code_tree": code_tree, "dirty": dirty,
            **{f"{p.replace('-', '_')}_version": _package(p) for p in PACKAGES}}


def key_of(version: dict[str, str]) -> str:
    """The cache key: everything but the commit (the trees stand for the code it holds)."""
    keyed = {k: v for k, v in version.items() if k != "git_commit"}
    return hashlib.sha256(json.dumps(keyed, sort_keys=True).encode()).hexdigest()[:16]


@cache
def current() -> tuple[str, dict[str, str]]:
    """(key, version) of the code this process runs, computed once per process."""
    version = code_version()
    return key_of(version), version


def run_tags() -> dict[str, str]:
    """Tags that record the code version on an MLflow run (MLflow's own git tag included)."""
    key, v = current()
    return {"mlflow.source.git.commit": v["git_commit"], "secl.code_version": key,
            "secl.code_dirty": v["dirty"], **{f"secl.{k}": val for k, val in v.items() if k.endswith("_version")}}
