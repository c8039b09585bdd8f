"""The GNM on-disk format, one owner: the folder layout, how each file is written and read, and
the one validation of test index files (docs/architecture.md, "On-disk dataset layout").

    DIR/<traj>/{0..T-1}.jpg                 frames (frame i is f"{i}.jpg", no leading zeros)
    DIR/<traj>/traj_data.pkl                dict(position=float64 (T, 2), yaw=float64 (T,)), protocol 4
    DIR/camera.json                         dataset settings (`drnwm.data.config.DatasetConfig.from_dir`)
    DIR/splits/<split>/traj_names.txt       one trajectory name per line
    DIR/splits/<split>/{time,rollout,navigation_eval}.pkl   NWM test indices:
                                            [(trajectory, current_time, min_offset, max_offset)]

Writers: the importers (`drnwm.data.ingest`), the synthetic world (`drnwm.synthetic.dataset`) and the
test fixture (`drnwm.data.testing`) write through `write_trajectory`, `write_camera_json`,
`write_traj_names` and `write_index`. Readers: `GNMDataset`, `data check`, `data.index` read
through `read_poses` (restricted unpickler + `parse_traj_data`), `read_traj_names`, `load_index`.
"""

from __future__ import annotations

import numbers
import os
import pickle
import re
import shutil
import tempfile
from pathlib import Path, PurePosixPath
from typing import Callable, Iterable, Mapping, Sequence

import numpy as np

from drnwm.data import safe_pickle
from drnwm.errors import DataError
from drnwm.utils.io import atomic_write_bytes, atomic_write_json, atomic_write_text, current_umask

POSE_FILE = "traj_data.pkl"
CAMERA_FILE = "camera.json"
SPLITS_DIR = "splits"
TRAJ_NAMES_FILE = "traj_names.txt"
PICKLE_PROTOCOL = 4  # NWM's / GNM's files


FRAME_FILE_RE = re.compile(r"^(\d+)\.jpg$")  # any digit-named .jpg (check, fingerprints); frame i is frame_name(i)


def frame_name(i: int) -> str:
    return f"{int(i)}.jpg"


# ----------------------------------------------------------------------------- names
def check_traj_name(name: str, source: str = "trajectory name") -> str:
    """`name` if it is one plain folder name directly inside the dataset root (no '/', '..',
    absolute path, NUL or backslash); DataError otherwise, so an index row or split file cannot
    read outside the root, nor name one trajectory two ways ('traj/', 'traj/.', './traj' are the
    folder 'traj': an index holding both would evaluate one case twice)."""
    if not isinstance(name, str) or not name or "\x00" in name or "\\" in name:
        raise DataError(f"{source}: invalid trajectory name {name!r}")
    parts = PurePosixPath(name).parts
    if name.startswith("/") or os.path.isabs(name) or any(p in ("..", ".") for p in parts) or not parts:
        raise DataError(f"{source}: trajectory name {name!r} points outside the dataset root "
                        "(names are folders inside it: no '..', no absolute paths)")
    if "/" in name:
        raise DataError(f"{source}: trajectory name {name!r} is not a plain folder name (a trajectory is one "
                        f"folder directly inside the dataset root: no '/', e.g. {parts[0]!r})")
    return name


def check_split_name(split: str) -> str:
    """`split` if it is one plain folder name (not '..', no '/'); DataError otherwise."""
    if (not isinstance(split, str) or not split or split in (".", "..") or "/" in split or "\\" in split
            or "\x00" in split or os.path.isabs(split)):
        raise DataError(f"invalid split name {split!r}: a split is one folder name under splits/ (no '/', no '..')")
    return split



# ----------------------------------------------------------------------------- poses
MAX_POSES = 10_000_000  # far beyond any real trajectory; bounds what a hostile pickle can make us allocate


def _is_pose_number(v: object) -> bool:
    """A real number (int, float or a numpy one, not a bool), or a 0-d real ndarray."""
    if type(v) is np.ndarray:
        return v.ndim == 0 and v.dtype.kind in "iuf"
    return isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)


def _pose_array(value: object, name: str, source: str) -> np.ndarray:
    """One traj_data field -> a float64 array, refusing anything that is not plain real numbers.

    np.asarray alone would silently drop imaginary parts, parse numeric strings, or try to allocate
    whatever a nested list built from shared (memoised) rows claims to be, so check first.
    """
    if isinstance(value, np.ndarray):
        arr = value
    elif isinstance(value, (list, tuple)):
        if len(value) > MAX_POSES:
            raise DataError(f"{source}: {name!r} has {len(value)} entries (more than {MAX_POSES})")
        # Each entry is a number or a row of at most 3 numbers (a list / tuple, or a 1-d real ndarray):
        # anything else (range, bytes, bytearray, 0-d or nested arrays, ...) np.asarray would expand
        # or allocate from whatever it claims (`[range(10**7)] * 100`: 457 bytes -> 8 GB).
        total = 0
        for item in value:
            if _is_pose_number(item):
                total += 1
            elif type(item) in (list, tuple) and len(item) <= 3 and all(_is_pose_number(v) for v in item):
                total += len(item)
            elif (type(item) is np.ndarray and item.ndim == 1 and len(item) <= 3
                  and item.dtype.kind in "iuf"):
                total += len(item)
            else:
                raise DataError(f"{source}: {name!r} holds a {type(item).__name__} entry; entries must be real "
                                "numbers or rows of at most 3 of them, as in (T, 2) / (T,)")
        if total > 3 * MAX_POSES:
            raise DataError(f"{source}: {name!r} holds {total} numbers (more than {3 * MAX_POSES})")
        try:
            arr = np.asarray(value)
        except (TypeError, ValueError, OverflowError) as e:
            raise DataError(f"{source}: {name!r} is not a numeric array ({e})") from e
    elif isinstance(value, (int, float, np.number)) and not isinstance(value, bool):
        arr = np.asarray(value)
    else:
        raise DataError(f"{source}: {name!r} is a {type(value).__name__}, not a numeric array")
    if arr.dtype.kind == "O":
        flat = arr.reshape(-1)
        if not all(isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool) for v in flat):
            raise DataError(f"{source}: {name!r} is an object array holding non-numbers")
        try:
            arr = arr.astype(np.float64)
        except (OverflowError, TypeError, ValueError) as e:  # 10**400: an int too large for a float
            raise DataError(f"{source}: {name!r} holds a number too large for a float64 ({e})") from None
    if arr.dtype.kind not in "iuf":
        raise DataError(f"{source}: {name!r} has dtype {arr.dtype}, expected real numbers (float or int)")
    return arr.astype(np.float64, copy=False)


def parse_traj_data(data: object, source: str) -> np.ndarray:
    """Validate a traj_data dict and return float64 (T, 3) poses (x, y, yaw).

    Accepted: position (T, 2) and yaw (T,) or (T, 1), any real int/float dtype (or lists, or object
    arrays of plain numbers); extra keys are ignored. Refused with DataError naming `source`:
    anything else (complex, strings, nested objects, wrong shapes, empty, NaN/inf).
    """
    if not isinstance(data, dict) or "position" not in data or "yaw" not in data:
        raise DataError(f"{source}: expected a dict with 'position' (T, 2) and 'yaw' (T,)")
    pos = _pose_array(data["position"], "position", source)
    yaw = _pose_array(data["yaw"], "yaw", source)
    if yaw.ndim == 2 and yaw.shape[1] == 1:  # some GNM exports store yaw as (T, 1)
        yaw = yaw[:, 0]
    if pos.ndim != 2 or pos.shape[1] != 2 or yaw.ndim != 1 or len(yaw) != len(pos):
        raise DataError(
            f"{source}: wrong pose shapes: position {tuple(pos.shape)} (want (T, 2)), yaw {tuple(yaw.shape)} (want (T,))"
        )
    if len(pos) == 0:
        raise DataError(f"{source}: empty trajectory (0 poses)")
    bad = ~(np.isfinite(pos).all(1) & np.isfinite(yaw))
    if bad.any():
        frames = np.flatnonzero(bad)
        raise DataError(f"{source}: non-finite pose at frame(s) {frames[:10].tolist()}{' ...' if len(frames) > 10 else ''}")
    return np.concatenate([pos, yaw[:, None]], 1)



def read_poses(path: str | os.PathLike, source: str | None = None) -> np.ndarray:
    """DIR/<traj>/traj_data.pkl -> float64 (T, 3) poses (x, y, yaw), through the restricted
    unpickler and `parse_traj_data` (DataError naming `source` for anything else)."""
    return parse_traj_data(safe_pickle.load(path), source or str(path))  # safe: restricted unpickler


def traj_data_bytes(position: np.ndarray, yaw: np.ndarray) -> bytes:
    """GNM's traj_data.pkl: dict(position=float64 (T, 2), yaw=float64 (T,)), pickle protocol 4."""
    data = {
        "position": np.ascontiguousarray(position, dtype=np.float64).reshape(-1, 2),
        "yaw": np.ascontiguousarray(yaw, dtype=np.float64).reshape(-1),
    }
    return pickle.dumps(data, protocol=PICKLE_PROTOCOL)



# ----------------------------------------------------------------------------- trajectory folders
def list_trajectories(root: str | os.PathLike) -> list[str]:
    """Sorted names of DIR's sub-folders holding a traj_data.pkl (hidden and temp folders excluded)."""
    root = Path(root)
    if not root.is_dir():
        raise DataError(f"{root}: not a folder")
    return sorted(
        p.name for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and p.name != SPLITS_DIR and (p / POSE_FILE).is_file()
    )



def write_trajectory(out_dir: str | os.PathLike, name: str, frames: Iterable[bytes], position: np.ndarray,
                     yaw: np.ndarray, extra_files: Mapping[str, bytes] | None = None, tmp_prefix: str | None = None,
                     tmp_suffix: str = "") -> Path:
    """Write one trajectory folder atomically, the one writer of traj_data.pkl: the JPEG bytes of
    `frames` (an iterable, consumed as it goes) as 0.jpg, 1.jpg, ..., traj_data.pkl and
    `extra_files` (file name -> bytes, e.g. an importer's provenance file) into a temp folder
    `<tmp_prefix>...<suffix>` in `out_dir`, then rename it to `out_dir/<name>`, replacing an existing
    folder (a symlink or file of that name is never followed nor removed: the rename fails). A folder
    named like a trajectory is therefore always complete; it gets a plain mkdir's mode
    (0777 & ~umask), its files a plain open()'s. Returns its path."""
    out_dir = Path(out_dir)
    check_traj_name(name)
    extra_files = dict(extra_files or {})
    for fname in extra_files:
        if fname in ("", ".", "..", POSE_FILE) or "/" in fname or "\\" in fname or FRAME_FILE_RE.match(fname):
            raise ValueError(f"{name}: extra file {fname!r} must be a plain file name other than a frame's or {POSE_FILE}")
    tmp = Path(tempfile.mkdtemp(prefix=tmp_prefix if tmp_prefix is not None else f".{name}.", suffix=tmp_suffix,
                                dir=out_dir))
    try:
        n = 0
        for i, jpeg in enumerate(frames):
            (tmp / frame_name(i)).write_bytes(jpeg)
            n += 1
        if n != len(position) or n != len(yaw):
            raise ValueError(f"{name}: {n} frames but {len(position)} poses")
        with open(tmp / POSE_FILE, "wb") as f:
            f.write(traj_data_bytes(position, yaw))
            f.flush()
            os.fsync(f.fileno())
        for fname, data in extra_files.items():
            (tmp / fname).write_bytes(data)
        os.chmod(tmp, 0o777 & ~current_umask())  # mkdtemp makes 0700 folders
        final = out_dir / name
        if final.is_dir() and not final.is_symlink():
            shutil.rmtree(final)
        os.replace(tmp, final)
        return final
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


# ----------------------------------------------------------------------------- camera.json
def write_camera_json(root: str | os.PathLike, meta: dict) -> Path:
    """DIR/camera.json, atomically (sorted keys)."""
    path = Path(root) / CAMERA_FILE
    atomic_write_json(path, meta)
    return path


# ----------------------------------------------------------------------------- splits
def split_file(root: str | os.PathLike, split: str) -> Path:
    """DIR/splits/<split>/traj_names.txt (the split name checked)."""
    return Path(root) / SPLITS_DIR / check_split_name(split) / TRAJ_NAMES_FILE


def read_traj_names(path: str | os.PathLike) -> list[str]:
    """One trajectory name per line; blank lines and surrounding whitespace ignored."""
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError as e:
        hint = ""
        if path.parent.name == "val":  # datasets written before validation splits existed
            hint = ("; `drnwm data split DIR` writes train/val/test (the test split stays the same for the same "
                    "seed and --test-fraction), `drnwm world generate` writes all three")
        raise DataError(f"{path}: cannot read split file ({e.strerror or e}){hint}") from e
    except OSError as e:
        raise DataError(f"{path}: cannot read split file ({e.strerror or e})") from e
    return [check_traj_name(line.strip(), str(path)) for line in text.splitlines() if line.strip()]



def write_traj_names(root: str | os.PathLike, split: str, names: Sequence[str]) -> Path:
    """DIR/splits/<split>/traj_names.txt, one name per line, atomically."""
    path = split_file(root, split)
    atomic_write_text(path, "".join(f"{n}\n" for n in names))  # names are checked when read
    return path


# ----------------------------------------------------------------------------- index files
def _frame_number(v, what: str) -> int:
    """An index time / offset as an int: ints and numpy ints as they are; a float (numpy or not)
    only when it is a whole number (int(10.9) would silently evaluate frame 10)."""
    if isinstance(v, (bool, str, bytes)) or not isinstance(v, numbers.Real):
        raise TypeError(f"{what} {v!r} is not a number")
    if isinstance(v, numbers.Integral):
        return int(v)
    f = float(v)
    if not f.is_integer():
        raise ValueError(f"{what} {v!r} is not a whole frame number (it would be truncated to {int(f)})"
                         if f == f and abs(f) != float("inf") else f"{what} {v!r} is not finite")
    return int(f)


def load_index(path: str | os.PathLike) -> list[tuple[str, int, int, int]]:
    """NWM test index: list of (trajectory, current_time, min_offset, max_offset)."""
    path = Path(path)
    data = safe_pickle.load(path)  # safe: restricted unpickler
    if not isinstance(data, (list, tuple)):
        raise DataError(f"{path}: expected a list of (traj, time, min_offset, max_offset), got {type(data).__name__}")
    out = []
    for i, row in enumerate(data):
        try:
            traj, t, lo, hi = row
            if not isinstance(traj, str):
                raise TypeError("want (str, int, int, int)")
            nums = [_frame_number(v, w) for v, w in ((t, "time"), (lo, "min_offset"), (hi, "max_offset"))]
        except (TypeError, ValueError) as e:
            raise DataError(f"{path}: entry {i} is not (traj, time, min_offset, max_offset): {row!r} ({e})") from None
        out.append((check_traj_name(traj, f"{path}: entry {i}"), *nums))
    return out


def write_index(path: str | os.PathLike, cases: Sequence[Case]) -> None:
    """Pickle (protocol 4, as NWM's files) a list of plain (str, int, int, int) tuples, atomically."""
    rows = [(str(a), int(b), int(c), int(d)) for a, b, c, d in cases]
    atomic_write_bytes(path, pickle.dumps(rows, protocol=PICKLE_PROTOCOL))



def index_problems(rows: Sequence, num_frames: Callable[[str], int] | Mapping[str, int], *,
                   horizon: int | None = None, fixed_offset: int | None = None,
                   context_size: int | None = None) -> list[str]:
    """Every problem of index rows (empty list = valid), each "entry i (row): what".

    Always: a (str, int, int, int) row, a known trajectory (`num_frames` raises DataError or the
    mapping lacks it), min_offset <= max_offset, current_time and current_time + both offsets
    are frames of it, and no two rows at the same (trajectory, current_time) (one case counted
    twice; `load_index` has already read 20.0 as 20). With a protocol (what `drnwm data
    make-index` writes): plain ints, room for `context_size` context frames, `horizon` frames after
    current_time, and min_offset = max_offset = `fixed_offset` (navigation) or else max_offset >= horizon.
    """
    protocol = horizon is not None
    problems, seen = [], set()
    for i, row in enumerate(rows):
        try:
            traj, t, lo, hi = row
        except (TypeError, ValueError):
            problems.append(f"entry {i} {row!r}: not a (traj, time, min_offset, max_offset) 4-tuple")
            continue
        ints = (t, lo, hi)
        if not isinstance(traj, str) or not all(
                (type(v) is int) if protocol else (isinstance(v, numbers.Integral) and not isinstance(v, bool))
                for v in ints):
            problems.append(f"entry {i} {row!r}: types must be (str, int, int, int)")
            continue
        where = f"entry {i} {(traj, t, lo, hi)}"
        try:
            n = num_frames[traj] if isinstance(num_frames, Mapping) else num_frames(traj)
        except KeyError:
            problems.append(f"{where}: unknown trajectory {traj!r}")
            continue
        except DataError as e:
            problems.append(f"{where}: {e}")
            continue
        key = (traj, int(t))
        if key in seen:
            problems.append(f"{where}: duplicate of an earlier row at trajectory {traj!r}, time {int(t)} "
                            "(each case once)")
        seen.add(key)
        if lo > hi:
            problems.append(f"{where}: min_offset > max_offset")
        bad = [v for v in (t, t + lo, t + hi) if not 0 <= v < n]
        if bad:
            problems.append(f"{where} reaches frame {bad[0]} outside trajectory {traj!r} (frames 0..{n - 1})")
        if not protocol:
            continue
        if context_size is not None and t < context_size - 1:
            problems.append(f"{where}: current_time {t} leaves no room for {context_size} context frames")
        if t + horizon > n - 1:
            problems.append(f"{where}: current_time {t} + horizon {horizon} is past the last frame {n - 1}")
        if fixed_offset is not None and not (lo == hi == fixed_offset):
            problems.append(f"{where}: goals are {fixed_offset} ahead, got [{lo}, {hi}]")
        if fixed_offset is None and hi < horizon:
            problems.append(f"{where}: max_offset {hi} below the horizon {horizon}")
    return problems


def validate_index(rows: list[tuple[str, int, int, int]], dataset, source: str = "index") -> list[tuple[str, int, int, int]]:
    """Check (traj, time, min_offset, max_offset) rows against `dataset` (a GNMDataset) with
    `index_problems`; returns the rows, or raises DataError naming the first bad entry (a silently
    clipped or wrapped index would evaluate the wrong frames)."""
    problems = index_problems(rows, dataset.num_frames)
    if problems:
        raise DataError(f"{source}: {problems[0]}")
    return rows
