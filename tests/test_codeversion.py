"""The code version that keys every cache: it moves with code under envs/, sentinel/ and flows/
and with the simulator and torch versions, and with nothing else (not reports/, bench/, docs)."""
from __future__ import annotations

import subprocess
from pathlib import Path

from sentinel import codeversion


def git(root: Path, *args: str) -> None:
    subprocess.run(["git", "-c", "user.email=t@t", "-c", "user.name=t", *args], cwd=root, check=True,
                   capture_output=True)


def repo(tmp_path: Path) -> Path:
    for d in ("envs", "sentinel", "flows", "reports", "bench", "docs"):
        (tmp_path / d).mkdir()
    (tmp_path / "envs" / "variants.py").write_text("CUBE = 0.02\n")
    (tmp_path / "sentinel" / "controller.py").write_text("EVERY = 4\n")
    (tmp_path / "flows" / "stages.py").write_text("COLLECT_OFFSET = 1000\n")
    (tmp_path / "reports" / "html.py").write_text("TITLE = 'SECL'\n")
    (tmp_path / "bench" / "round.py").write_text("ROUNDS = 3\n")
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


def test_flows_code_shapes_cached_results_reports_and_bench_do_not(tmp_path):
    """A flow's seed offsets and stage logic decide what a cached task computes: a change under
    flows/ (uncommitted or committed) gives a new key; reports/ and bench/ compute no cached
    result, so changing them keeps the key."""
    root = repo(tmp_path)
    clean = codeversion.code_version(root)

    (root / "flows" / "stages.py").write_text("COLLECT_OFFSET = 2000\n")
    edited = codeversion.code_version(root)
    assert edited["dirty"] != "clean" and codeversion.key_of(edited) != codeversion.key_of(clean)
    (root / "flows" / "tasks.py").write_text("RETRIES = 1\n")  # an untracked new flow module counts too
    assert codeversion.code_version(root)["dirty"] not in ("clean", edited["dirty"])

    git(root, "add", ".")
    git(root, "commit", "-qm", "new seed offsets")
    committed = codeversion.code_version(root)
    assert committed["dirty"] == "clean" and committed["code_tree"] != clean["code_tree"]
    assert codeversion.key_of(committed) != codeversion.key_of(clean)

    (root / "reports" / "html.py").write_text("TITLE = 'SECL report'\n")
    (root / "bench" / "round.py").write_text("ROUNDS = 5\n")
    assert codeversion.code_version(root) == committed  # uncommitted: not part of the key
    git(root, "commit", "-qam", "report title, bench rounds")
    later = codeversion.code_version(root)
    assert later["git_commit"] != committed["git_commit"] and codeversion.key_of(later) == codeversion.key_of(committed)


def test_a_code_folder_missing_from_the_repository_is_left_out(tmp_path):
    """A checkout without one of the folders (here flows/) still keys on the trees it has, so a
    commit elsewhere keeps its key (a failed tree lookup would fall back to the commit)."""
    root = repo(tmp_path)
    git(root, "rm", "-rq", "flows")
    git(root, "commit", "-qm", "no flows")
    before = codeversion.code_version(root)
    assert before["code_tree"] != before["git_commit"]
    (root / "docs" / "notes.md").write_text("more notes\n")
    git(root, "commit", "-qam", "docs")
    assert codeversion.key_of(codeversion.code_version(root)) == codeversion.key_of(before)


def test_without_git_the_key_hashes_the_source(tmp_path):
    root = tmp_path
    (root / "envs").mkdir()
    (root / "sentinel").mkdir()
    (root / "sentinel" / "policy.py").write_text("D = 128\n")
    before = codeversion.code_version(root)
    assert before["git_commit"] == "none"
    (root / "sentinel" / "policy.py").write_text("D = 256\n")
    after = codeversion.code_version(root)
    assert after["dirty"] != before["dirty"]
    (root / "flows").mkdir()
    (root / "flows" / "stages.py").write_text("COLLECT_OFFSET = 1000\n")
    assert codeversion.code_version(root)["dirty"] != after["dirty"]


def test_runs_record_the_version():
    tags = codeversion.run_tags()
    key, version = codeversion.current()
    assert tags["secl.code_version"] == key and tags["mlflow.source.git.commit"] == version["git_commit"]
    assert tags["secl.torch_version"] == version["torch_version"]
