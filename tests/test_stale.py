"""bench/stale.py: a kept result older than a change to the code it measures fails, unless declared with why."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
STALE = ROOT / "bench" / "stale.py"


def git(repo: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=repo, check=True, capture_output=True, text=True,
                          env={"GIT_AUTHOR_NAME": "t", "GIT_AUTHOR_EMAIL": "t@t", "GIT_COMMITTER_NAME": "t",
                               "GIT_COMMITTER_EMAIL": "t@t", "PATH": "/usr/bin:/bin"}).stdout.strip()


def run(repo: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(STALE), "--root", str(repo)], capture_output=True, text=True)


@pytest.fixture
def repo(tmp_path):
    if shutil.which("git") is None:
        pytest.skip("git is not installed")
    (tmp_path / "stages").mkdir()
    (tmp_path / "bench" / "results").mkdir(parents=True)
    (tmp_path / "stages" / "mass.py").write_text("x = 1\n")
    git(tmp_path, "init", "-q")
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-q", "-m", "code")
    measured = git(tmp_path, "rev-parse", "HEAD")
    (tmp_path / "bench" / "results" / "mass.json").write_text(json.dumps({"commit": measured, "figures": {}}))
    git(tmp_path, "add", ".")
    git(tmp_path, "commit", "-q", "-m", "kept result")
    return tmp_path


def test_a_result_at_the_code_it_measures_is_fresh(repo):
    (repo / "README.md").write_text("docs only\n")  # a change to what it does not measure
    git(repo, "add", ".")
    git(repo, "commit", "-q", "-m", "docs")
    res = run(repo)
    assert res.returncode == 0, res.stderr
    assert "mass" in res.stdout and "fresh" in res.stdout


def test_a_deliberately_stale_result_fails_until_declared_and_a_fresh_declared_one_fails_too(repo):
    (repo / "stages" / "mass.py").write_text("x = 2\n")
    git(repo, "add", ".")
    git(repo, "commit", "-q", "-m", "change the measured code")
    res = run(repo)
    assert res.returncode == 1
    assert "mass.json: stale" in res.stderr and "regenerate it" in res.stderr
    (repo / "bench" / "stale.json").write_text(json.dumps({"declared": {"mass": "not rerun: the test says why"}}))
    assert run(repo).returncode == 0
    # regenerated at HEAD: the declaration must go
    head = git(repo, "rev-parse", "HEAD")
    (repo / "bench" / "results" / "mass.json").write_text(json.dumps({"commit": head, "figures": {}}))
    res = run(repo)
    assert res.returncode == 1 and "fresh, yet declared stale" in res.stderr


def test_a_result_without_a_commit_in_this_history_is_not_fresh(repo):
    (repo / "bench" / "results" / "batch.json").write_text(json.dumps({"commit": "0" * 40, "figures": {}}))
    res = run(repo)
    assert res.returncode == 1 and "batch.json: unknown" in res.stderr


def test_the_projects_own_results_pass_their_check():
    """What CI runs: every kept result fresh or declared with why (bench/stale.json)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    res = run(ROOT)
    assert res.returncode == 0, res.stderr
