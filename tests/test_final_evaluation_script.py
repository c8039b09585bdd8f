"""scripts/final_evaluation.sh: valid bash, and it refuses to render the final set from a working
tree with uncommitted changes (the set is rendered only after the commit that freezes the choices)."""

import shutil
import subprocess
from pathlib import Path

import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "final_evaluation.sh"


def test_the_script_parses():
    assert subprocess.run(["bash", "-n", str(SCRIPT)], capture_output=True).returncode == 0


@pytest.mark.skipif(shutil.which("git") is None, reason="git is not installed")
def test_a_dirty_tree_is_refused_before_anything_is_rendered(tmp_path):
    run = lambda *a: subprocess.run(a, cwd=tmp_path, capture_output=True, text=True)  # noqa: E731
    run("git", "init", "-q")
    (tmp_path / "f.txt").write_text("one\n")
    run("git", "add", "f.txt")
    run("git", "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "one")
    (tmp_path / "f.txt").write_text("two\n")  # an uncommitted change
    res = run("bash", str(SCRIPT), "cdit", "acdit", str(tmp_path / "final"))
    assert res.returncode == 2 and "uncommitted changes" in res.stderr
    assert not (tmp_path / "final").exists()
