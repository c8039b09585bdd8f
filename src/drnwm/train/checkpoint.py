"""Training checkpoints: everything `--resume` needs to continue bit-exactly, loadable with
`torch.load(weights_only=True)`.

Layout of `<out_dir>/checkpoint.pt` (a plain dict of tensors and plain Python types):
    version, step, world_size, config (dict), model, ema, optim, sched (state dicts),
    rng: list over ranks of {torch, cuda, numpy, python} states, history (per-step mean loss),
    dataset_meta (what export needs: image size, spacing, camera, context size).

The trainer's parts (model, ema, optim, sched) are saved and restored by a
`drnwm.utils.resume.ResumeState`, the mechanism the tokenizer loops resume with too; `rng` holds
each rank's `capture_rng()`.

The data position is the step itself: the batch of step s is a pure function of (seed, s)
(see `sampler.ResumableBatchSampler`), so nothing else about the data order has to be stored.
"""

from __future__ import annotations

import contextlib
import errno
import os
import shutil
import socket
import stat
import warnings
from pathlib import Path

import torch

from drnwm.errors import CheckpointError, ConfigError, OutputError
from drnwm.utils.io import atomic_torch_save, atomic_write_text
from drnwm.utils.torch_load import load_weights_only

CHECKPOINT_NAME = "checkpoint.pt"
FORMAT_VERSION = 1


def _check_layout(path: Path, ck: dict) -> None:
    """The fields `--resume` reads, with their types (a CheckpointError naming the first bad one,
    instead of a KeyError / TypeError deep inside training)."""
    def bad(field: str, why: str):
        return CheckpointError(f"{path} is a broken training checkpoint: {field} {why}")

    def is_int(v):
        return isinstance(v, int) and not isinstance(v, bool)

    for key in ("model", "ema", "optim", "sched", "step", "history", "world_size", "rng"):
        if key not in ck:
            raise bad(repr(key), "is missing")
    for key in ("model", "ema"):
        v = ck[key]
        if not isinstance(v, dict):
            raise bad(repr(key), f"is a {type(v).__name__}, not a state dict")
        odd = [str(k) for k, t in v.items() if not isinstance(k, str) or not isinstance(t, torch.Tensor)]
        if odd:
            raise bad(repr(key), f"holds non-tensor entries ({', '.join(odd[:5])})")
    optim = ck["optim"]
    if (not isinstance(optim, dict) or not isinstance(optim.get("state"), dict)
            or not isinstance(optim.get("param_groups"), list)
            or not all(isinstance(g, dict) and isinstance(g.get("params"), list) for g in optim["param_groups"])):
        raise bad("'optim'", "is not an optimizer state dict (state, param_groups)")
    sched = ck["sched"]
    if not isinstance(sched, dict) or not is_int(sched.get("last_epoch")):
        raise bad("'sched'", "is not a learning-rate scheduler state dict")
    if not is_int(ck["step"]) or ck["step"] < 0:
        raise bad("'step'", f"is {ck['step']!r}, not a step number")
    if not is_int(ck["world_size"]) or ck["world_size"] < 1:
        raise bad("'world_size'", f"is {ck['world_size']!r}")
    hist = ck["history"]
    if not isinstance(hist, list) or not all(isinstance(h, (int, float)) and not isinstance(h, bool) for h in hist):
        raise bad("'history'", "is not a list of numbers")
    rng = ck["rng"]
    if (not isinstance(rng, list) or not rng or not all(isinstance(r, dict) for r in rng)
            or not all(isinstance(r.get("torch"), torch.Tensor) and r["torch"].dtype == torch.uint8
                       and isinstance(r.get("numpy"), dict) and isinstance(r.get("python"), dict) for r in rng)):
        raise bad("'rng'", "is not a list of per-rank random-number states")


def save_checkpoint(path: str | Path, state: dict) -> None:
    atomic_torch_save(path, {"version": FORMAT_VERSION, **state})


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    ckpt = load_weights_only(path, CheckpointError, "checkpoint")
    if not isinstance(ckpt, dict) or ckpt.get("version") != FORMAT_VERSION or "model" not in ckpt:
        raise CheckpointError(f"{path} is not a drnwm training checkpoint (format {FORMAT_VERSION})")
    _check_layout(path, ckpt)
    return ckpt


def is_training_checkpoint(path: str | Path) -> bool:
    """True for a file written by save_checkpoint (cheap check of the pickle's keys)."""
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True, mmap=True)
    except Exception:  # noqa: BLE001
        return False
    return isinstance(ckpt, dict) and ckpt.get("version") == FORMAT_VERSION and "ema" in ckpt and "config" in ckpt


def strip_prefix(state_dict: dict, prefix: str = "_orig_mod.") -> dict:
    """Remove torch.compile's / DDP's key prefix."""
    return {k[len(prefix):] if k.startswith(prefix) else k: v for k, v in state_dict.items()}


NUMBERED_DIR = "checkpoints"
LATEST_NAME = "latest"


def numbered_name(step: int) -> str:
    return f"step_{int(step):07d}.pt"


def _numbered_step(path: Path) -> int | None:
    """The step of a numbered checkpoint's name (`step_NNNNNNN.pt`, 7 or more digits), else None."""
    digits = path.name[5:-3]
    ok = path.name.startswith("step_") and path.name.endswith(".pt") and digits.isascii() and digits.isdigit()
    return int(digits) if ok else None


def save_numbered(out_dir: str | Path, step: int, keep_last: int, state: dict) -> Path:
    """Write `out_dir/checkpoints/step_NNNNNNN.pt`, point `checkpoints/latest` (a text file holding
    its name) and `out_dir/checkpoint.pt` (a hard link, or a copy where links are not supported) at
    it, then remove numbered checkpoints beyond the newest `keep_last` (0 = keep all). Each file
    is replaced atomically, so `checkpoint.pt` is always a complete checkpoint."""
    out_dir = Path(out_dir)
    folder = out_dir / NUMBERED_DIR
    path = folder / numbered_name(step)
    save_checkpoint(path, state)
    main = out_dir / CHECKPOINT_NAME
    tmp = out_dir / f".{CHECKPOINT_NAME}.link.tmp"
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    try:
        os.link(path, tmp)
    except OSError:  # no hard links here (some network / FUSE file systems): a copy
        shutil.copyfile(path, tmp)
    os.replace(tmp, main)
    atomic_write_text(folder / LATEST_NAME, path.name + "\n")
    if keep_last and keep_last > 0:
        # Only the checkpoints this run wrote up to now compete for the `keep_last` places: after a
        # rollback (a resume from an earlier checkpoint) the higher-numbered files are those of the
        # abandoned continuation; ranking them as newer deleted the file just written and left
        # `latest` naming nothing. They stay until this run reaches (and replaces) their steps.
        # Ranked by the step number the name holds, not by the name: past step 9,999,999 the
        # names grow a digit ("step_10000000.pt" < "step_9999999.pt" as text) and a sort by name
        # deleted the newest checkpoints.
        numbered = sorted((n, p) for p in folder.glob("step_*.pt") if (n := _numbered_step(p)) is not None and n <= step)
        for _, old in numbered[:-keep_last]:
            if old != path:
                with contextlib.suppress(FileNotFoundError):
                    old.unlink()
    return path


def latest_checkpoint(run_dir: str | Path) -> Path:
    """The newest checkpoint of a run folder: `checkpoint.pt` (always the newest), else the one
    `checkpoints/latest` names. CheckpointError when the folder holds none."""
    run_dir = Path(run_dir)
    if (run_dir / CHECKPOINT_NAME).is_file():
        return run_dir / CHECKPOINT_NAME
    pointer = run_dir / NUMBERED_DIR / LATEST_NAME
    if pointer.is_file():
        name = pointer.read_text().strip()
        if "/" not in name and (run_dir / NUMBERED_DIR / name).is_file():
            return run_dir / NUMBERED_DIR / name
    raise CheckpointError(f"{run_dir} holds no training checkpoint ({CHECKPOINT_NAME} or {NUMBERED_DIR}/{LATEST_NAME})")


# ---------------------------------------------------------------------------------------------
# one run per folder

LOCK_NAME = ".lock"  # held (flock) by the run writing the folder; left in place when it ends


def check_new_run_folder(run_dir: str | Path) -> None:
    """A new run (not --resume) takes a missing or empty folder only: a folder holding any file
    (numbered checkpoints, metrics, config.json, the user's own files) belongs to something else,
    and a new run would overwrite its checkpoints, cut its metrics and keep its config.json.
    ConfigError naming what is there and how to go on."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        return
    if not run_dir.is_dir():
        raise ConfigError(f"train.out_dir {run_dir} is a file, not a folder")
    held = sorted(p.name for p in run_dir.iterdir() if p.name != LOCK_NAME)
    if not held:
        return
    listed = ", ".join(held[:6]) + (" ..." if len(held) > 6 else "")
    try:
        latest_checkpoint(run_dir)
    except CheckpointError:
        raise ConfigError(f"train.out_dir {run_dir} is not empty ({listed}) and holds no checkpoint to resume: "
                          "a new run needs a new or empty folder (choose another train.out_dir)") from None
    raise ConfigError(f"train.out_dir {run_dir} holds a run ({listed}): pass --resume to continue it, or choose "
                      "another train.out_dir (a new run needs a new or empty folder)")


class RunLock:
    """An exclusive lock (flock) on `run_dir/.lock`, held while a run writes the folder, so that two
    runs (two starts, or a start and a --resume) never interleave their checkpoints and logs. The
    kernel drops it when the process ends, however it ends. Where the file system cannot lock
    (some network mounts) the run goes on with a warning. The lock file is the run's own: a
    `.lock` that is a symlink, a hard link of another file, a FIFO, a device or a folder is an
    OutputError (never followed, nor written into)."""

    def __init__(self, run_dir: str | Path):
        self.run_dir = Path(run_dir)
        self.path = self.run_dir / LOCK_NAME
        self._fd: int | None = None

    def acquire(self) -> "RunLock":
        try:
            import fcntl
        except ImportError:  # no flock on this platform
            return self
        try:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            # O_NOFOLLOW: a `.lock` that is a symlink is refused (ELOOP) instead of followed, and the
            # lock's "pid ... on host" line written over the link's target (any file of the user's);
            # O_NONBLOCK: a FIFO there opens at once instead of waiting for a writer.
            fd = os.open(self.path, os.O_RDWR | os.O_CREAT | os.O_NOFOLLOW | os.O_NONBLOCK, 0o666)
        except OSError as e:
            raise OutputError(self._not_a_lock_file(e)) from None
        try:  # only our own plain file: a hard link to another file (st_nlink > 1), a FIFO or a
            st = os.fstat(fd)  # device would have its contents replaced by the lock's line
        except OSError as e:
            os.close(fd)
            raise OutputError(self._not_a_lock_file(e)) from None
        if not stat.S_ISREG(st.st_mode) or st.st_nlink != 1:
            os.close(fd)
            what = (f"a file with {st.st_nlink} hard links (another file's contents)" if stat.S_ISREG(st.st_mode)
                    else "a FIFO" if stat.S_ISFIFO(st.st_mode) else "not a regular file")
            raise OutputError(self._refused(what))
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 200, 0).decode("utf-8", "replace").strip() or "another process"
            os.close(fd)
            raise OutputError(f"train.out_dir {self.run_dir} is in use by another run ({holder}): wait for it "
                              "to end, or choose another train.out_dir") from None
        except OSError as e:
            os.close(fd)
            warnings.warn(f"cannot lock {self.path} ({e.strerror or e}): nothing stops a second run from "
                          "writing the same folder")
            return self
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"pid {os.getpid()} on {socket.gethostname()}\n".encode(), 0)
        self._fd = fd
        return self

    def _refused(self, what: str) -> str:
        return (f"cannot lock the run folder {self.run_dir}: {self.path} is {what}, not a lock file, and the run "
                "would write its lock line into it: remove it (the run creates its own), or choose another "
                "train.out_dir")

    def _not_a_lock_file(self, e: OSError) -> str:
        """One line for an `.lock` that cannot be opened as the run's lock file."""
        what = {errno.ELOOP: "a symbolic link", errno.EISDIR: "a folder", errno.ENXIO: "a socket or device"}.get(e.errno)
        return self._refused(what) if what else f"cannot lock the run folder {self.run_dir}: {e.strerror or e}"

    def release(self) -> None:
        if self._fd is not None:
            os.close(self._fd)  # closing the descriptor releases the flock
            self._fd = None

    def __enter__(self) -> "RunLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()
