"""The benchmarks' provenance: the commit a run records is the code it ran."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

from rephoto.bench.common import git_commit

pytestmark = pytest.mark.skipif(shutil.which("git") is None, reason="needs git")


def _repo(path: Path) -> str:
    """A one-commit git repository at ``path``; its short HEAD."""
    path.mkdir()

    def git(*args: str) -> str:
        return subprocess.run(["git", "-C", str(path), *args], check=True, capture_output=True, text=True).stdout

    git("init", "-q")
    (path / "a.txt").write_text("one\n")
    git("add", "a.txt")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    return git("rev-parse", "--short", "HEAD").strip()


def test_the_commit_is_marked_dirty_only_where_tracked_files_changed(tmp_path: Path) -> None:
    clean, dirty = tmp_path / "clean", tmp_path / "dirty"
    head_clean, head_dirty = _repo(clean), _repo(dirty)
    (clean / "untracked.txt").write_text("not part of the code\n")
    (dirty / "a.txt").write_text("two\n")
    assert git_commit(clean) == head_clean
    assert git_commit(dirty) == f"{head_dirty}-dirty"
    assert git_commit(tmp_path) == "unknown"  # not a checkout


def test_the_commit_is_the_one_at_the_first_call(tmp_path: Path) -> None:
    repo = tmp_path / "r"
    first = _repo(repo)
    assert git_commit(repo) == first
    (repo / "a.txt").write_text("two\n")  # a change made while a run goes on
    assert git_commit(repo) == first
