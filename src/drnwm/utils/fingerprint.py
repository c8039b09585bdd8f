"""Fingerprints of files: cheap ones from (name, size, mtime_ns), and content hashes that stay
the same wherever the files are copied (checkpoint folders, a package's source, a dataset's files).
"""

from __future__ import annotations

import hashlib
import os
import stat
from pathlib import Path


def stat_line(name: str, st: os.stat_result) -> str:
    """The (name, size, mtime_ns) line a cheap fingerprint hashes."""
    return f"{name}\0{st.st_size}\0{st.st_mtime_ns}\n"


def files_fingerprint(path: str | os.PathLike | None) -> str | None:
    """Fingerprint of a file or of every file under a folder (e.g. tokenizer / matcher weights);
    None when `path` is None or does not exist."""
    if path is None:
        return None
    path = Path(path)
    if not path.exists():
        return None
    h = hashlib.sha256()
    if path.is_file():
        h.update(stat_line(path.name, path.stat()).encode("utf-8", "surrogateescape"))
        return h.hexdigest()[:32]
    lines = []
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            p = Path(dirpath) / name
            try:
                st = p.stat()
            except OSError:
                continue
            if stat.S_ISREG(st.st_mode):
                lines.append(stat_line(str(p.relative_to(path)), st))
    for line in sorted(lines):
        h.update(line.encode("utf-8", "surrogateescape"))
    return h.hexdigest()[:32]


# files of a checkpoint folder that document it and cannot change what it computes
DOC_SUFFIXES = (".md",)


def content_fingerprint(path: str | os.PathLike | None, skip_docs: bool = False,
                        only_suffixes: tuple[str, ...] | None = None) -> str | None:
    """sha256 (hex, 32 chars) of the CONTENTS of a file, or of every regular file under a folder with
    its relative path (e.g. a checkpoint folder: config, weights, tokenizer), so the same weights
    give the same value wherever they are copied; None when `path` is None or is not on disk (the
    `oracle` / `copy-last` pseudo-checkpoints). ``skip_docs`` leaves out a folder's documentation
    (`*.md`: README, notes), so editing a checkpoint's README keeps its value; ``only_suffixes``
    keeps a folder's files with those suffixes only (e.g. ``(".py",)``: a package's source)."""
    if path is None:
        return None
    path = Path(path)
    if not path.exists():
        return None
    files = [path] if path.is_file() else sorted(
        p for p in path.rglob("*")
        if p.is_file() and not p.is_symlink() and not (skip_docs and p.suffix.lower() in DOC_SUFFIXES)
        and (only_suffixes is None or p.suffix in only_suffixes))
    h = hashlib.sha256()
    for p in files:
        rel = p.name if p == path else p.relative_to(path).as_posix()
        h.update(rel.encode("utf-8", "surrogateescape") + b"\0")
        with open(p, "rb") as f:
            for block in iter(lambda: f.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()[:32]
