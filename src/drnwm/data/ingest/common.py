"""What both importers share: image crop/resize/encode, atomic trajectory folders, resumable
parallel driver over input files, and the import summary.

Resuming. Each trajectory is written into `OUT/.tmp-<name>-<random>/` and renamed to `OUT/<name>`
only once all its frames, `traj_data.pkl` and its provenance file are on disk, so a folder named
like a trajectory is always complete. When every trajectory of one input file is in place, the
worker writes the input's manifest `OUT/.ingest/<key>.json` (atomically). A restarted import skips
inputs whose manifest matches (same file size, mtime and options) and whose trajectories all exist
and were written from that same input; it redoes the others, replacing any trajectory folder left
from the interrupted attempt, and removes stale `.tmp-<name>*` folders of its inputs' trajectory
names. Output is a deterministic function of the inputs and options, so an interrupted and resumed
import is byte-identical to an uninterrupted one.

Ownership. An import writes only its own trajectory folders, `.ingest/`, `ingest_summary.json`
and `camera.json`. Each trajectory folder records the sha256 of the input file it came from
(`SOURCE_FILE`); an existing folder is replaced only by an input with the same content, so a
second batch whose file names repeat the first's, or a folder the import did not write, is refused
(the input is skipped with the reason). Names of the dataset's own files and folders (`splits`,
`camera.json`, hidden names, ...) are refused as trajectory names, and so are names that cannot be
one line of a split file (control characters, line separators, leading / trailing whitespace).
`camera.json` is written only when absent or identical unless the caller asks to overwrite it.

Reading. Every file of the output folder the import reads (`camera.json`, provenance files,
manifests) and every input it hashes is opened non-blocking and checked to be a regular file
before a byte is read (`read_regular_text`, `open_regular`): a FIFO there is a DataError naming
it, never a hang.
"""

from __future__ import annotations

import concurrent.futures as cf
import hashlib
import json
import math
import multiprocessing
import os
import re
import shutil
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import cv2
import numpy as np
from tqdm import tqdm

from drnwm.data import layout
from drnwm.data.ingest.split import split_line_problem
from drnwm.data.layout import traj_data_bytes  # noqa: F401  (importers' name for it)
from drnwm.utils.io import NotRegularFileError, open_regular  # noqa: F401  (one owner: a FIFO never blocks)
from drnwm.errors import ConfigError, DataError, OutputError
from drnwm.utils.io import atomic_write_json
from drnwm.utils.text import printable

MANIFEST_DIR = ".ingest"
SUMMARY_FILE = "ingest_summary.json"
TMP_PREFIX = ".tmp-"
SOURCE_FILE = ".drnwm-source.json"  # in each trajectory folder: the input (by content) that wrote it
# names the dataset root uses for itself (compared case-insensitively: datasets move between file systems)
RESERVED_NAMES = (layout.SPLITS_DIR, layout.CAMERA_FILE, "world.json", SUMMARY_FILE, MANIFEST_DIR, "README.md")
_RESERVED_LOWER = frozenset(n.lower() for n in RESERVED_NAMES)
_HASH_CHUNK = 1 << 20
MAX_METADATA_BYTES = 16 * 2**20  # camera.json, provenance files and manifests are a few kB
JPEG_QUALITY = 95
FPS = 4.0


class InputSkipped(Exception):
    """Raised inside a worker: this input cannot be used; the message is the reason."""


@dataclass(frozen=True)
class ImageOptions:
    width: int = 320
    height: int = 240
    crop: bool = True  # centre-crop to width/height before resizing; False squashes the aspect

    @property
    def aspect(self) -> float:
        return self.width / self.height


def parse_size(text: str) -> tuple[int, int]:
    """'320x240' -> (320, 240) (width, height)."""
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", text or "")
    if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
        raise ConfigError(f"--size must look like WIDTHxHEIGHT (e.g. 320x240), got {text!r}")
    return int(m.group(1)), int(m.group(2))


# ----------------------------------------------------------------------------- images

def center_crop_to_aspect(image: np.ndarray, aspect: float) -> np.ndarray:
    """(H, W, C) -> the largest centred (h, w, C) window with w / h = aspect (rounded)."""
    h, w = image.shape[:2]
    if w / h > aspect:
        new_w = max(1, int(round(h * aspect)))
        x0 = (w - new_w) // 2
        return image[:, x0 : x0 + new_w]
    new_h = max(1, int(round(w / aspect)))
    y0 = (h - new_h) // 2
    return image[y0 : y0 + new_h]


def process_image(image_bgr: np.ndarray, opts: ImageOptions) -> bytes:
    """(H, W, 3) uint8 BGR -> JPEG bytes at opts' size (cropped to its aspect when opts.crop)."""
    if opts.crop:
        image_bgr = center_crop_to_aspect(image_bgr, opts.aspect)
    if image_bgr.shape[:2] != (opts.height, opts.width):
        shrinking = image_bgr.shape[0] >= opts.height and image_bgr.shape[1] >= opts.width
        image_bgr = cv2.resize(
            np.ascontiguousarray(image_bgr),
            (opts.width, opts.height),
            interpolation=cv2.INTER_AREA if shrinking else cv2.INTER_LINEAR,
        )
    ok, buf = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # pragma: no cover - OpenCV only fails here on empty input
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_encoded_image(data: bytes | np.ndarray) -> np.ndarray:
    """JPEG/PNG bytes -> (H, W, 3) uint8 BGR. Raises ValueError when undecodable."""
    arr = np.frombuffer(bytes(data), dtype=np.uint8) if not isinstance(data, np.ndarray) else data.view(np.uint8).ravel()
    if arr.size == 0:
        raise ValueError("empty image data")
    image = cv2.imdecode(arr, cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError(f"undecodable image ({arr.size} bytes)")
    return image


# ----------------------------------------------------------------------------- trajectories

@dataclass
class Trajectory:
    """One output trajectory: JPEG frames and poses (float64 (T, 2), (T,)); `source`: the
    provenance written beside them (`source_record`), set by the driver."""

    name: str
    jpegs: list[bytes]
    position: np.ndarray
    yaw: np.ndarray
    source: dict | None = None

    @property
    def num_frames(self) -> int:
        return len(self.jpegs)

    def metres(self) -> float:
        if len(self.position) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.position, axis=0), axis=1).sum())


def write_trajectory(out_dir: Path, traj: Trajectory) -> None:
    """Write `traj` (frames, poses and its provenance) into a temp folder `.tmp-<name>-*`, then
    rename it to OUT/<name>, replacing a folder the caller has checked is this input's own
    (`claim_name`): `drnwm.data.layout.write_trajectory`, with the provenance file among the
    folder's files, so it is in place before the folder is visible."""
    source = {} if traj.source is None else {
        SOURCE_FILE: (json.dumps(traj.source, indent=2, sort_keys=True) + "\n").encode()}
    layout.write_trajectory(out_dir, traj.name, traj.jpegs, traj.position, traj.yaw, extra_files=source,
                            tmp_prefix=f"{TMP_PREFIX}{traj.name}-")


# ----------------------------------------------------------------------------- reading the output folder



def read_regular_text(path: Path, max_bytes: int = MAX_METADATA_BYTES) -> str | None:
    """The text of a small metadata file of the output folder; None when it does not exist.
    NotRegularFileError (a DataError) when it is not a regular file (`open_regular`); ValueError
    when it is larger than `max_bytes` or not UTF-8 (a corrupt file); OSError when unreadable."""
    try:
        f = open_regular(path)
    except FileNotFoundError:
        return None
    with f:
        data = f.read(max_bytes + 1)
    if len(data) > max_bytes:
        raise ValueError(f"{path}: larger than {max_bytes} bytes, not a file drnwm wrote")
    return data.decode("utf-8")  # UnicodeDecodeError is a ValueError


# ----------------------------------------------------------------------------- names and ownership

def name_problem(name: str) -> str | None:
    """Why `name` cannot be a trajectory folder of an imported dataset, or None."""
    if not name or name.startswith(".") or any(c in name for c in "/\\\x00"):
        return (f"trajectory name {name!r} (from the input's file name) is empty, not one folder name, or "
                "hidden (names starting with '.' are reserved for temporary and cache folders, and loaders "
                "skip them); rename the input file")
    problem = split_line_problem(name, " (from the input's file name)")
    if problem:
        return f"{problem}; rename the input file"
    if name.lower() in _RESERVED_LOWER:
        return (f"trajectory name {name!r} (from the input's file name) is reserved for the dataset's own "
                f"files ({', '.join(RESERVED_NAMES)}); rename the input file")
    return None


def file_sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open_regular(path) as f:
        while chunk := f.read(_HASH_CHUNK):
            h.update(chunk)
    return h.hexdigest()


def source_record(path: Path, sha256: str) -> dict:
    """The provenance of a trajectory: its input's file name, size and content hash."""
    return {"input": path.name, "sha256": sha256, "size": path.stat().st_size}


def read_source(folder: Path) -> dict | None:
    """The provenance recorded in a trajectory folder; None when it has none (or it is unreadable).
    NotRegularFileError when the provenance path is not a regular file (a FIFO is never opened
    blocking)."""
    try:
        text = read_regular_text(folder / SOURCE_FILE)
        rec = json.loads(text) if text is not None else None
    except NotRegularFileError:
        raise
    except (OSError, ValueError):
        return None
    return rec if isinstance(rec, dict) and isinstance(rec.get("sha256"), str) else None


def claim_name(out_dir: Path, name: str, sha256: str) -> None:
    """InputSkipped unless OUT/<name> is free or holds a trajectory written from an input with
    content `sha256` (then it may be replaced)."""
    problem = name_problem(name)
    if problem:
        raise InputSkipped(problem)
    path = out_dir / name
    if not path.exists() and not path.is_symlink():
        return
    if path.is_symlink() or not path.is_dir():
        raise InputSkipped(f"{path} exists and is not a trajectory folder; rename the input or import into "
                           "another folder")
    owner = read_source(path)
    if owner is None:
        raise InputSkipped(f"{path} exists and was not written by `drnwm data import` (no {SOURCE_FILE}); "
                           "move it away or import into another folder")
    if owner["sha256"] != sha256:
        raise InputSkipped(f"{path} holds a trajectory imported from another input ({owner.get('input')!r}, "
                           f"sha256 {owner['sha256'][:12]}...); rename this input or import into another folder")


def split_segments(valid_step: np.ndarray, min_frames: int) -> list[tuple[int, int]]:
    """Maximal runs of usable steps -> frame ranges [start, stop) with at least `min_frames` frames.

    valid_step (T-1,) bool: step i -> i+1 is usable (forward motion, both ticks valid).
    A run of usable steps a..b-1 yields the frames a..b (both ends of every step).
    """
    segments = []
    n_steps = len(valid_step)
    i = 0
    while i < n_steps:
        if not valid_step[i]:
            i += 1
            continue
        j = i
        while j < n_steps and valid_step[j]:
            j += 1
        if j - i + 1 >= min_frames:
            segments.append((i, j + 1))
        i = j
    return segments


def forward_steps(position: np.ndarray, yaw: np.ndarray, eps: float = 1e-5) -> np.ndarray:
    """(T, 2), (T,) -> (T-1,) bool: the robot moved forward (GNM's rule).

    Forward displacement of step i -> i+1 in the robot frame of i, `dx cos(yaw_i) + dy sin(yaw_i)`,
    must be at least `eps` (GNM's `is_backwards` uses eps = 1e-5, so standing still also cuts).
    """
    d = np.diff(position, axis=0)
    fwd = d[:, 0] * np.cos(yaw[:-1]) + d[:, 1] * np.sin(yaw[:-1])
    return fwd >= eps


def wrap_angle(theta: np.ndarray) -> np.ndarray:
    """Wrap to [-pi, pi) (numpy twin of drnwm.geometry.se2.wrap_angle)."""
    return np.remainder(np.asarray(theta, dtype=np.float64) + math.pi, 2 * math.pi) - math.pi


# ----------------------------------------------------------------------------- driver

@dataclass
class InputResult:
    input: str
    key: str
    status: str  # "ok" | "skipped"
    reason: str = ""
    trajectories: list[dict] = field(default_factory=list)  # {name, frames, seconds, metres}
    warnings: list[str] = field(default_factory=list)


def input_key(path: Path, base_name: str) -> str:
    """Manifest file stem for one input: its output base name plus a short hash of the path."""
    digest = hashlib.sha1(str(path.resolve()).encode()).hexdigest()[:8]
    safe = re.sub(r"[^A-Za-z0-9_.-]", "_", base_name)[:100]
    return f"{safe}-{digest}"


def _fingerprint(path: Path, options: dict) -> dict:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "options": options}


def _manifest_path(out_dir: Path, key: str) -> Path:
    return out_dir / MANIFEST_DIR / f"{key}.json"


def _reusable(out_dir: Path, path: Path, key: str, options: dict) -> InputResult | None:
    """The recorded result of an input already imported: same size, mtime and options, and every
    trajectory it lists still holds what this input wrote (its recorded content hash)."""
    mpath = _manifest_path(out_dir, key)
    try:
        text = read_regular_text(mpath)
        if text is None:
            return None
        man = json.loads(text)
        if man.get("fingerprint") != json.loads(json.dumps(_fingerprint(path, options))):
            return None
        sha = man["source"]["sha256"]
        res = InputResult(**man["result"])
    except NotRegularFileError:
        raise
    except (OSError, ValueError, TypeError, KeyError, AttributeError):
        return None
    for t in res.trajectories:
        folder = out_dir / t["name"]
        if not (folder / layout.POSE_FILE).is_file() or (read_source(folder) or {}).get("sha256") != sha:
            return None
    return res


def _remove_previous(out_dir: Path, key: str) -> None:
    """Before redoing an input, drop the trajectories its stale manifest lists (options changed)
    that are still its own: written from the content it recorded (or, for a manifest of an
    importer that recorded no provenance, folders without one)."""
    mpath = _manifest_path(out_dir, key)
    try:
        text = read_regular_text(mpath)
    except NotRegularFileError:
        raise
    except (OSError, ValueError):
        text = ""  # unreadable: dropped below, as a corrupt one
    if text is None:
        return
    try:
        man = json.loads(text)
        names = [t["name"] for t in man["result"]["trajectories"]]
        sha = (man.get("source") or {}).get("sha256")
    except (ValueError, TypeError, KeyError, AttributeError):
        names, sha = [], None
    mpath.unlink(missing_ok=True)
    for name in names:
        if not isinstance(name, str) or name_problem(name):
            continue
        folder = out_dir / name
        if folder.is_symlink() or not folder.is_dir():
            continue
        owner = read_source(folder)
        if owner is not None:
            own = owner["sha256"] == sha
        else:
            own = sha is None and not (folder / SOURCE_FILE).exists()
        if own:
            shutil.rmtree(folder, ignore_errors=True)


# A worker: (path, base name, options) -> (trajectories to write, warnings). Raises InputSkipped.
Worker = Callable[[Path, str, dict], tuple[list[Trajectory], list[str]]]


def run_one(worker: Worker, path: str, base: str, out_dir: str, key: str, options: dict) -> dict:
    """Process one input in a worker process: build, write, then record the manifest."""
    path_p, out_p = Path(path), Path(out_dir)
    res = InputResult(input=str(path), key=key, status="ok")
    try:
        fingerprint = _fingerprint(path_p, options)  # before reading: a later change is seen on resume
        sha = file_sha256(path_p)
        trajs, warnings = worker(path_p, base, options)
        res.warnings = list(warnings)
        for traj in trajs:  # every name checked before any is written: an input is refused whole
            claim_name(out_p, traj.name, sha)
        source = source_record(path_p, sha)
        for traj in trajs:
            traj.source = source
            write_trajectory(out_p, traj)
            res.trajectories.append(
                {
                    "name": traj.name,
                    "frames": traj.num_frames,
                    "seconds": (traj.num_frames - 1) / FPS,
                    "metres": round(traj.metres(), 6),
                }
            )
        if not trajs:
            res.warnings.append("no usable trajectory (all segments too short or backwards)")
    except InputSkipped as e:
        return asdict(InputResult(input=str(path), key=key, status="skipped", reason=str(e)))
    except Exception as e:  # a broken input must never abort the run
        return asdict(
            InputResult(input=str(path), key=key, status="skipped", reason=f"{type(e).__name__}: {e}")
        )
    manifest = {"input": str(path), "fingerprint": fingerprint, "source": source, "result": asdict(res)}
    atomic_write_json(_manifest_path(out_p, key), manifest)
    return asdict(res)


def run_import(
    worker: Worker,
    inputs: Sequence[tuple[Path, str]],
    out_dir: str | os.PathLike,
    options: dict,
    workers: int = 1,
    dataset: str = "custom",
    progress: bool = True,
    meta: dict | None = None,
    overwrite_camera: bool = False,
) -> dict:
    """Run `worker` over `inputs` ((path, base trajectory name) pairs), resumably, in parallel.

    `meta`: the camera.json to write; an existing one with other content is a DataError (before
    any work) unless `overwrite_camera`. Returns the summary dict (also written atomically to
    OUT/ingest_summary.json).
    """
    out = Path(out_dir)
    if meta is not None and not overwrite_camera:
        _check_camera(out, meta)
    elif meta is not None:
        _read_camera(out)  # a FIFO / device there is refused before any work, even when overwriting
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / MANIFEST_DIR).mkdir(exist_ok=True)
    except OSError as e:  # a file in the way, a read-only parent
        raise OutputError(f"cannot create the dataset folder {out}: {e.strerror or e}") from None
    # half-written trajectories of a killed run: temp folders of this import's own trajectory names only
    own_tmp = tuple(f"{TMP_PREFIX}{b}" for _, b in inputs if not name_problem(b))
    for stale in out.glob(f"{TMP_PREFIX}*"):
        if own_tmp and stale.name.startswith(own_tmp) and stale.is_dir() and not stale.is_symlink():
            shutil.rmtree(stale, ignore_errors=True)

    bases = [b for _, b in inputs if not name_problem(b)]
    dupes = sorted({b for b in bases if bases.count(b) > 1})
    if dupes:
        raise DataError(f"several inputs would produce the same trajectory names: {', '.join(dupes[:5])}")

    results: dict[int, dict] = {}
    todo: list[tuple[int, Path, str, str]] = []
    reused_inputs = 0
    for i, (path, base) in enumerate(inputs):
        key = input_key(path, base)
        if not path.is_file():
            reason = "not a regular file (a FIFO, device or folder)" if path.exists() else "file not found"
            results[i] = asdict(InputResult(str(path), key, "skipped", reason))
            continue
        problem = name_problem(base)
        if problem:
            results[i] = asdict(InputResult(str(path), key, "skipped", problem))
            continue
        reused = _reusable(out, path, key, options)
        if reused is not None:
            results[i] = asdict(reused)
            reused_inputs += 1
        else:
            _remove_previous(out, key)
            todo.append((i, path, base, key))

    bar = tqdm(total=len(inputs), initial=len(inputs) - len(todo), desc=f"import {dataset}",
               unit="file", disable=not progress)
    if workers <= 1 or len(todo) <= 1:
        for i, path, base, key in todo:
            results[i] = run_one(worker, str(path), base, str(out), key, options)
            bar.update(1)
    else:
        ctx = multiprocessing.get_context("spawn")  # no fork of a process that may hold threads
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx) as pool:
            futures = {pool.submit(run_one, worker, str(p), b, str(out), k, options): i for i, p, b, k in todo}
            for fut in cf.as_completed(futures):
                results[futures[fut]] = fut.result()
                bar.update(1)
    bar.close()

    ordered = [results[i] for i in range(len(inputs))]
    summary = summarize(ordered, dataset)
    if meta is not None and _read_camera(out) != _normalized(meta):
        try:
            layout.write_camera_json(out, meta)
        except OSError as e:  # e.g. a folder named camera.json
            raise OutputError(f"cannot write {out / layout.CAMERA_FILE}: {e.strerror or e}") from None
    atomic_write_json(out / SUMMARY_FILE, summary)
    summary["reused_inputs"] = reused_inputs  # not written: the file is run-independent
    return summary


def _normalized(meta: dict) -> dict:
    return json.loads(json.dumps(meta))


def _read_camera(out: Path) -> object:
    """The parsed OUT/camera.json; None when absent, a marker string when unreadable.
    NotRegularFileError when it is not a regular file (a FIFO is refused, never opened blocking), even with
    --overwrite-camera: the import did not put it there."""
    path = out / layout.CAMERA_FILE
    if not path.exists() and not path.is_symlink():
        return None
    try:
        text = read_regular_text(path)
        return json.loads(text) if text is not None else "<unreadable: a dangling symlink>"
    except NotRegularFileError as e:
        if path.is_dir():  # as before: a folder in the way is an OutputError when camera.json is written
            return f"<unreadable: {e}>"
        raise
    except (OSError, ValueError) as e:
        return f"<unreadable: {e}>"


def _check_camera(out: Path, meta: dict) -> None:
    """DataError when OUT/camera.json exists with other settings than this import's `meta`."""
    have, want = _read_camera(out), _normalized(meta)
    if have is None or have == want:
        return
    if isinstance(have, dict):
        keys = sorted(k for k in set(have) | set(want) if have.get(k) != want.get(k))
        diff = ", ".join(f"{k} {have.get(k)!r} != {want.get(k)!r}" for k in keys[:4])
    else:
        diff = str(have)
    raise DataError(f"{out / layout.CAMERA_FILE} exists with other settings than this {want.get('dataset')} import "
                    f"({diff}); import into another folder, or pass --overwrite-camera to replace it")


def summarize(results: list[dict], dataset: str) -> dict:
    trajs = [t for r in results for t in r["trajectories"]]
    frames = sum(t["frames"] for t in trajs)
    seconds = sum(t["seconds"] for t in trajs)
    return {
        "dataset": dataset,
        "inputs": len(results),
        "imported_inputs": sum(r["status"] == "ok" for r in results),
        "trajectories": len(trajs),
        "frames": frames,
        "seconds": round(seconds, 3),
        "hours": round(seconds / 3600.0, 6),
        "metres": round(sum(t["metres"] for t in trajs), 3),
        "skipped": [{"input": r["input"], "reason": r["reason"]} for r in results if r["status"] != "ok"],
        "warnings": [{"input": r["input"], "warning": w} for r in results for w in r["warnings"]],
        "per_input": [
            {"input": r["input"], "status": r["status"], "trajectories": [t["name"] for t in r["trajectories"]]}
            for r in results
        ],
    }


def dataset_meta(dataset: str, spacing: float | None) -> dict | None:
    """camera.json for an imported real dataset: its name and waypoint spacing, no intrinsics.

    Read by `DatasetConfig.from_dir`, so the folder works whatever it is called. No `image_size`
    key on purpose: the loader then keeps NWM's 224 x 224 model input.
    """
    if spacing is None:
        return None
    return {
        "dataset": dataset,
        "camera": None,
        "fps": int(FPS),
        "metric_waypoint_spacing": float(spacing),
        "crop_aspect": 4 / 3,
        "context_size": 4,
    }


def format_summary(summary: dict) -> str:
    lines = [
        f"{summary['dataset']}: {summary['trajectories']} trajectories, {summary['frames']} frames, "
        f"{summary['hours']:.3f} h, {summary['metres']:.1f} m from {summary['imported_inputs']}/"
        f"{summary['inputs']} inputs ({summary.get('reused_inputs', 0)} already done)"
    ]

    def one_line(text: object) -> str:  # an input named "x\ny.h5" must not break the listing's lines
        return printable(text, keep_newlines=False)

    for s in summary["skipped"]:
        lines.append(f"  skipped {one_line(s['input'])}: {one_line(s['reason'])}")
    for w in summary["warnings"]:
        lines.append(f"  warning {one_line(w['input'])}: {one_line(w['warning'])}")
    return "\n".join(lines)

