"""Output folders owned by one command, and the fingerprint of the data a result was computed from.

A command that writes a folder of files (`drnwm plan --out DIR`) owns it through `DIR/manifest.json`:
{"schema", "command", "complete", "files": [the names this run wrote, in order], "config": {...}}.
Claiming the folder for a new run (`OutputFolder.claim`) removes the files an earlier run of the
same command left there (only names the command itself writes), so a re-run with fewer cases keeps
no stale case files; a folder holding anything else (another command's output, the user's files)
is refused, never emptied. Readers (`plan-compare`) read only the files a complete manifest lists
(`read_manifest`, `read_listed`), so a file dropped into the folder later is never counted.

`cases_fingerprint` hashes the CONTENTS of every file a set of cases reads (frames, pose files,
the dataset's camera.json / world.json): two results computed on a dataset regenerated in place
between them get different values even though the path is the same.
"""

from __future__ import annotations

import json
import os
import re
import stat
import sys
from pathlib import Path
from typing import Sequence

from drnwm.errors import DataError, OutputError
from drnwm.utils.io import NotRegularFileError, atomic_write_bytes, atomic_write_json, open_regular

MANIFEST = "manifest.json"
SCHEMA = "drnwm-output/1"
MAX_FILE_BYTES = 64 << 20  # no manifest or case file is anywhere near this; a larger one is not ours


def _temp_of(name: str, patterns: Sequence[re.Pattern]) -> bool:
    """An `atomic_open` temp file (`.NAME.xxxx.tmp`) of one of the command's files (a killed write)."""
    m = re.fullmatch(r"\.(.+)\.[^.]+\.tmp", name)
    return bool(m) and (m.group(1) == MANIFEST or any(p.fullmatch(m.group(1)) for p in patterns))


class OutputFolder:
    """The output folder of one run of `command` (module doc). `patterns`: regexes of the file names
    the command writes there; `config`: what the run was made with (kept in the manifest)."""

    def __init__(self, folder: Path, command: str, patterns: Sequence[str], config: dict):
        self.folder, self.command, self.config = Path(folder), command, config
        self.patterns = [re.compile(p) for p in patterns]
        self.files: list[str] = []

    @classmethod
    def claim(cls, folder: str | os.PathLike, command: str, patterns: Sequence[str], config: dict) -> "OutputFolder":
        """Take `folder` for a new run: refuse it if it holds anything but an earlier run of `command`,
        remove that run's files, and write an incomplete manifest before any other file."""
        out = cls(Path(folder), command, patterns, config)
        stale = out._check_folder()
        out.begin()  # first: a removal that fails half-way leaves an incomplete run, never a "complete" one
        out._remove(stale)
        return out

    @classmethod
    def resume(cls, folder: str | os.PathLike, command: str, patterns: Sequence[str]) -> tuple["OutputFolder", dict]:
        """A finished run of `command` in `folder`, to add files to (`drnwm plan --append`): (the
        folder, its manifest). Nothing is written or removed until `begin()`: the caller first checks
        that the new files belong to that run, and sets `config`."""
        m = read_manifest(folder, command)
        out = cls(Path(folder), command, patterns, m["config"])
        out.files = [f for f in m["files"] if any(p.fullmatch(f) for p in out.patterns)]
        return out, m

    def begin(self) -> None:
        """The run starts writing: the manifest says incomplete until `finish()`."""
        self._write_manifest(complete=False)

    def _ours(self, name: str) -> bool:
        return name == MANIFEST or any(p.fullmatch(name) for p in self.patterns) or _temp_of(name, self.patterns)

    def _check_folder(self) -> list[str]:
        """The files of an earlier run of the command in the folder (created if missing); OutputError
        when it holds anything else."""
        folder, cmd = self.folder, self.command
        if folder.exists() and not folder.is_dir():
            raise OutputError(f"--out {folder}: exists and is not a folder")
        try:
            folder.mkdir(parents=True, exist_ok=True)
            names = sorted(os.listdir(folder))
        except OSError as e:
            raise OutputError(f"--out {folder}: {e.strerror or e}") from None
        if MANIFEST in names:
            other = _manifest_command(folder / MANIFEST)
            if other != cmd:
                raise OutputError(f"--out {folder}: holds the output of `drnwm {other}`, not of `drnwm {cmd}`; "
                                  "choose another folder")
        foreign = [n for n in names if not (self._ours(n) and stat.S_ISREG(os.lstat(folder / n).st_mode))]
        if foreign:
            shown = ", ".join(foreign[:3]) + (f" and {len(foreign) - 3} more" if len(foreign) > 3 else "")
            raise OutputError(f"--out {folder}: holds files that `drnwm {cmd}` did not write ({shown}); give an "
                              f"empty folder, a new one, or an earlier `drnwm {cmd}` output folder")
        return [n for n in names if n != MANIFEST]

    def _remove(self, stale: list[str]) -> None:
        for n in stale:
            try:
                os.unlink(self.folder / n)
            except FileNotFoundError:
                pass
            except OSError as e:
                raise OutputError(f"--out {self.folder}: cannot remove the earlier run's {n} "
                                  f"({e.strerror or e})") from None
        if stale:
            print(f"note: {self.folder}: removed {len(stale)} file(s) of an earlier `drnwm {self.command}` run",
                  file=sys.stderr)

    def _write_manifest(self, complete: bool) -> None:
        atomic_write_json(self.folder / MANIFEST, {"schema": SCHEMA, "command": self.command, "complete": complete,
                                                   "files": self.files, "config": self.config})

    def _record(self, name: str) -> None:
        if name not in self.files:
            self.files.append(name)
            self._write_manifest(complete=False)

    def _checked(self, name: str) -> Path:
        if not any(p.fullmatch(name) for p in self.patterns):
            raise ValueError(f"{name!r} is not a file `drnwm {self.command}` writes")
        return self.folder / name

    def write_json(self, name: str, obj) -> None:
        atomic_write_json(self._checked(name), obj)
        self._record(name)

    def write_bytes(self, name: str, data: bytes) -> None:
        atomic_write_bytes(self._checked(name), data)
        self._record(name)

    def finish(self) -> None:
        """Mark the run complete (readers refuse an incomplete one: it was interrupted)."""
        self._write_manifest(complete=True)


def _read_regular(path: Path) -> bytes:
    """A regular file's bytes (a FIFO, device or folder is refused without blocking)."""

    try:
        with open_regular(path) as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except NotRegularFileError as e:
        raise DataError(str(e)) from None
    except OSError as e:
        raise DataError(f"{path}: cannot read it ({e.strerror or e})") from None
    if len(data) > MAX_FILE_BYTES:
        raise DataError(f"{path}: larger than {MAX_FILE_BYTES >> 20} MiB; not a drnwm output file")
    return data


def _load_json(path: Path):
    try:
        return json.loads(_read_regular(path))
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as e:
        raise DataError(f"{path}: not valid JSON ({type(e).__name__})") from None


def _manifest_command(path: Path) -> str:
    m = _load_json(path)
    if not isinstance(m, dict) or m.get("schema") != SCHEMA or not isinstance(m.get("command"), str):
        raise OutputError(f"{path}: not a drnwm output manifest; choose another folder")
    return m["command"]


def read_manifest(folder: str | os.PathLike, command: str) -> dict:
    """The manifest of a COMPLETE run of `command` in `folder`; DataError (one line) otherwise."""
    folder = Path(folder)
    if not folder.is_dir():
        raise DataError(f"{folder}: not a folder (give `drnwm {command}` output folders)")
    path = folder / MANIFEST
    if not os.path.lexists(path):
        raise DataError(f"{folder}: no {MANIFEST}: not a `drnwm {command}` output folder, or one written before "
                        f"output folders had manifests; re-run `drnwm {command} --out {folder}`")
    m = _load_json(path)
    files = m.get("files") if isinstance(m, dict) else None
    if (not isinstance(m, dict) or m.get("schema") != SCHEMA or not isinstance(m.get("config"), dict)
            or not isinstance(files, list)
            or not all(isinstance(f, str) and f and f == os.path.basename(f) and f not in (".", "..", MANIFEST)
                       for f in files)):
        raise DataError(f"{path}: malformed manifest (schema, config or files)")
    if m.get("command") != command:
        raise DataError(f"{folder}: the output of `drnwm {m.get('command')}`, not of `drnwm {command}`")
    if m.get("complete") is not True:
        raise DataError(f"{folder}: its `drnwm {command}` run did not finish (interrupted or still running); "
                        "re-run it")
    return m


def read_listed_json(folder: str | os.PathLike, name: str):
    """One file a manifest lists, parsed as JSON (the name was checked by `read_manifest`)."""
    path = Path(folder) / name
    if not os.path.lexists(path):
        raise DataError(f"{path}: listed in {MANIFEST} but missing; re-run the command")
    return _load_json(path)
