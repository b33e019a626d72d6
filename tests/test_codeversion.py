"""The code version that keys every cache: it moves with code under envs/ and sentinel/ and with
the simulator and torch versions, and with nothing else."""
from __future__ import annotations

import subprocess
from pathlib import Path

from sentinel import codeversion


def git(root: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], cwd=root, check=True,
                   capture_output=True)


def repo(tmp_path: Path) -> Path:
    for d in ("envs", "sentinel", "docs"):
        (tmp_path / d).mkdir()
    (tmp_path / "envs" / "variants.py").write_text("CUBE = 0.02\n")
    (tmp_path / "sentinel" / "controller.py").write_text("EVERY = 4\n")
    (tmp_path / "docs" / "notes.md").write_text("notes\n")
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-qm", "init")
    return tmp_path


def test_code_version_follows_code_under_envs_and_sentinel(tmp_path):
    root = repo(tmp_path)
    clean = codeversion.code_version(root)
    assert clean["dirty"] == "clean" and len(clean["git_commit"]) == 40
    assert {"mani_skill_version", "sapien_version", "torch_version"} <= set(clean)

    (root / "docs" / "notes.md").write_text("edited\n")  # not code the results depend on
    assert codeversion.code_version(root) == clean

    (root / "sentinel" / "controller.py").write_text("EVERY = 8\n")
    edited = codeversion.code_version(root)
    assert edited["dirty"] != "clean" and codeversion.key_of(edited) != codeversion.key_of(clean)
    (root / "sentinel" / "controller.py").write_text("EVERY = 2\n")  # another uncommitted edit, another key
    assert codeversion.code_version(root)["dirty"] not in ("clean", edited["dirty"])

    (root / "sentinel" / "controller.py").write_text("EVERY = 4\n")
    assert codeversion.code_version(root) == clean
    (root / "envs" / "new_task.py").write_text("X = 1\n")  # untracked code counts too
    assert codeversion.code_version(root)["dirty"] != "clean"

    git(root, "add", ".")
    git(root, "commit", "-qm", "new task")
    committed = codeversion.code_version(root)
    assert committed["dirty"] == "clean" and committed["git_commit"] != clean["git_commit"]
    assert codeversion.key_of(committed) != codeversion.key_of(clean)

    (root / "docs" / "notes.md").write_text("a commit elsewhere\n")  # a new commit, the same code: the same key
    git(root, "commit", "-qam", "docs")
    docs = codeversion.code_version(root)
    assert docs["git_commit"] != committed["git_commit"] and codeversion.key_of(docs) == codeversion.key_of(committed)


def test_without_git_the_key_hashes_the_source(tmp_path):
    root = tmp_path
    (root / "envs").mkdir()
    (root / "sentinel").mkdir()
    (root / "sentinel" / "policy.py").write_text("D = 128\n")
    before = codeversion.code_version(root)
    assert before["git_commit"] == "none"
    (root / "sentinel" / "policy.py").write_text("D = 256\n")
    assert codeversion.code_version(root)["dirty"] != before["dirty"]


def test_runs_record_the_version():
    tags = codeversion.run_tags()
    key, version = codeversion.current()
    assert tags["secl.code_version"] == key and tags["mlflow.source.git.commit"] == version["git_commit"]
    assert tags["secl.torch_version"] == version["torch_version"]
