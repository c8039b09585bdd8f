"""Which code produced a result: the package version, a hash of its source, and the git commit.

A results.json or a training run's `runs.jsonl` header records `code_version()`, so a number can be
traced to the code that measured it even after the working tree moved on (or ran from a frozen copy
of `src/` via PYTHONPATH, where the commit of the main checkout says nothing)."""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

from drnwm.utils.fingerprint import content_fingerprint

PACKAGE_DIR = Path(__file__).resolve().parents[1]  # src/drnwm (or site-packages/drnwm)


@functools.lru_cache(maxsize=1)
def source_sha256(package_dir: Path = PACKAGE_DIR) -> str:
    """sha256 (32 hex chars) of every ``*.py`` file of the package with its relative path: the same
    code gives the same value wherever it is installed or copied."""
    return content_fingerprint(package_dir, only_suffixes=(".py",))


@functools.lru_cache(maxsize=1)
def git_state(package_dir: Path = PACKAGE_DIR) -> dict | None:
    """{"commit", "dirty"} of the git work tree holding the package's source, or None (an installed
    wheel, a copied `src/`, no git). `dirty` is whether the package's own files differ from the commit."""
    def git(*args):
        return subprocess.run(["git", "-C", str(package_dir), *args], capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
    try:
        # the package must be tracked there: a copy installed into an ignored .venv inside some
        # repository would otherwise report that repository's commit
        git("ls-files", "--error-unmatch", "__init__.py")
        commit = git("rev-parse", "HEAD")
        dirty = bool(git("status", "--porcelain", "--", "."))
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": commit, "dirty": dirty}


def code_version() -> dict:
    """{"drnwm": version, "source_sha256": ..., "git": {"commit", "dirty"} or None}."""
    from drnwm.version import __version__

    return {"drnwm": __version__, "source_sha256": source_sha256(), "git": git_state()}
