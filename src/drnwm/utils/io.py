"""Atomic file writes: write to a temp file in the same folder, fsync, then rename over the target.

A reader never sees a half-written checkpoint, cache shard or report: it sees the old file or the
new one. Used for everything that matters (checkpoints, caches, reports, datasets' metadata).
"""

from __future__ import annotations

import contextlib
import json
import os
import stat
import tempfile
from pathlib import Path
from typing import IO, Any, Iterator

from drnwm.errors import DataError, OutputError


def current_umask() -> int:
    """The process umask (read by setting and restoring it: os has no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "wb") -> Iterator[IO]:
    """Open a temp file next to `path` for writing; on clean exit fsync and rename it to `path`.

    On an exception the temp file is removed and `path` is left untouched.
    """
    if "w" not in mode:
        raise ValueError(f"atomic_open is for writing, got mode {mode!r}")
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as e:  # read-only folder, a file where a folder should be, disk full
        raise OutputError(f"cannot write {path}: {e.strerror or e}") from None
    try:
        # mkstemp creates the file 0600: give it the mode a plain open() would (0666 & ~umask)
        os.fchmod(fd, 0o666 & ~current_umask())
        with os.fdopen(fd, mode) as f:
            yield f
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> None:
    with atomic_open(path, "wb") as f:
        f.write(data)


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    with atomic_open(path, "w") as f:
        f.write(text)


def atomic_write_json(path: str | os.PathLike, obj: Any, indent: int = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, sort_keys=True) + "\n")


def atomic_torch_save(path: str | os.PathLike, obj: Any) -> None:
    # lazy (here and below): writing text or JSON through this module must not import torch
    import torch

    with atomic_open(path, "wb") as f:
        torch.save(obj, f)


def atomic_save_safetensors(path: str | os.PathLike, tensors: dict, metadata: dict | None = None) -> None:
    from safetensors.torch import save

    tensors = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    atomic_write_bytes(path, save(tensors, metadata=metadata))


class NotRegularFileError(DataError):
    """A frame / pose path that is a FIFO, device, socket or folder: never opened for reading
    (a FIFO would block forever)."""


def open_regular(path: str | os.PathLike):
    """Open `path` for binary reading only if it is a regular file (FIFOs are opened non-blocking
    and refused, so nothing hangs); NotRegularFileError otherwise. OSError as open() raises it."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        mode = os.fstat(fd).st_mode
        if not stat.S_ISREG(mode):
            what = ("a folder" if stat.S_ISDIR(mode) else "a FIFO" if stat.S_ISFIFO(mode) else
                    "a socket" if stat.S_ISSOCK(mode) else "a device")
            raise NotRegularFileError(f"{path}: is {what}, not a regular file; it was not read")
        os.set_blocking(fd, True)
        return os.fdopen(fd, "rb")
    except BaseException:
        os.close(fd)
        raise
