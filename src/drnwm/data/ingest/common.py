"""What both importers share: image crop/resize/encode, atomic trajectory folders, resumable
parallel driver over input files, and the import summary.

Resuming. Each trajectory is written into `OUT/.tmp-<name>-<random>/` and renamed to `OUT/<name>`
only once all its frames and `traj_data.pkl` are on disk, so a folder named like a trajectory is
always complete. When every trajectory of one input file is in place, the worker writes the
input's manifest `OUT/.ingest/<key>.json` (atomically). A restarted import skips inputs whose
manifest matches (same file size, mtime and options) and whose trajectories all exist; it redoes
the others, replacing any trajectory folder left from the interrupted attempt, and removes stale
`.tmp-*` folders. Output is a deterministic function of the inputs and options, so an interrupted
and resumed import is byte-identical to an uninterrupted one.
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
from drnwm.data.layout import traj_data_bytes  # noqa: F401  (importers' name for it)
from drnwm.errors import ConfigError, DataError
from drnwm.utils.io import atomic_write_json

MANIFEST_DIR = ".ingest"
SUMMARY_FILE = "ingest_summary.json"
TMP_PREFIX = ".tmp-"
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
    """One output trajectory: JPEG frames and poses (float64 (T, 2), (T,))."""

    name: str
    jpegs: list[bytes]
    position: np.ndarray
    yaw: np.ndarray

    @property
    def num_frames(self) -> int:
        return len(self.jpegs)

    def metres(self) -> float:
        if len(self.position) < 2:
            return 0.0
        return float(np.linalg.norm(np.diff(self.position, axis=0), axis=1).sum())


def write_trajectory(out_dir: Path, traj: Trajectory) -> None:
    """Write `traj` into a temp folder `.tmp-<name>-*`, then rename it to OUT/<name> (replacing a
    leftover of an interrupted attempt at this same input: same content); `drnwm.data.layout`."""
    if traj.num_frames != len(traj.position) or traj.num_frames != len(traj.yaw):
        raise ValueError(f"{traj.name}: {traj.num_frames} frames but {len(traj.position)} poses")
    layout.write_trajectory(out_dir, traj.name, traj.jpegs, traj.position, traj.yaw,
                            tmp_prefix=f"{TMP_PREFIX}{traj.name}-")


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
    mpath = _manifest_path(out_dir, key)
    if not mpath.is_file():
        return None
    try:
        man = json.loads(mpath.read_text())
        if man.get("fingerprint") != json.loads(json.dumps(_fingerprint(path, options))):
            return None
        res = InputResult(**man["result"])
    except (OSError, ValueError, TypeError, KeyError):
        return None
    if all((out_dir / t["name"] / layout.POSE_FILE).is_file() for t in res.trajectories):
        return res
    return None


def _remove_previous(out_dir: Path, key: str) -> None:
    """Before redoing an input, drop the trajectories its stale manifest lists (options changed)."""
    mpath = _manifest_path(out_dir, key)
    if not mpath.is_file():
        return
    try:
        names = [t["name"] for t in json.loads(mpath.read_text())["result"]["trajectories"]]
    except (OSError, ValueError, TypeError, KeyError):
        names = []
    mpath.unlink(missing_ok=True)
    for name in names:
        if name and "/" not in name and not name.startswith("."):
            shutil.rmtree(out_dir / name, ignore_errors=True)


# A worker: (path, base name, options) -> (trajectories to write, warnings). Raises InputSkipped.
Worker = Callable[[Path, str, dict], tuple[list[Trajectory], list[str]]]


def run_one(worker: Worker, path: str, base: str, out_dir: str, key: str, options: dict) -> dict:
    """Process one input in a worker process: build, write, then record the manifest."""
    path_p, out_p = Path(path), Path(out_dir)
    res = InputResult(input=str(path), key=key, status="ok")
    try:
        trajs, warnings = worker(path_p, base, options)
        res.warnings = list(warnings)
        for traj in trajs:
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
    manifest = {"input": str(path), "fingerprint": _fingerprint(path_p, options), "result": asdict(res)}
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
) -> dict:
    """Run `worker` over `inputs` ((path, base trajectory name) pairs), resumably, in parallel.

    Returns the summary dict (also written atomically to OUT/ingest_summary.json).
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / MANIFEST_DIR).mkdir(exist_ok=True)
    for stale in out.glob(f"{TMP_PREFIX}*"):  # half-written trajectories of a killed run
        shutil.rmtree(stale, ignore_errors=True)

    bases = [b for _, b in inputs]
    dupes = sorted({b for b in bases if bases.count(b) > 1})
    if dupes:
        raise DataError(f"several inputs would produce the same trajectory names: {', '.join(dupes[:5])}")

    results: dict[int, dict] = {}
    todo: list[tuple[int, Path, str, str]] = []
    for i, (path, base) in enumerate(inputs):
        key = input_key(path, base)
        if not path.is_file():
            results[i] = asdict(InputResult(str(path), key, "skipped", "file not found"))
            continue
        reused = _reusable(out, path, key, options)
        if reused is not None:
            results[i] = asdict(reused)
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
    if meta is not None:
        layout.write_camera_json(out, meta)
    atomic_write_json(out / SUMMARY_FILE, summary)
    summary["reused_inputs"] = len(inputs) - len(todo)  # not written: the file is run-independent
    return summary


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
    for s in summary["skipped"]:
        lines.append(f"  skipped {s['input']}: {s['reason']}")
    for w in summary["warnings"]:
        lines.append(f"  warning {w['input']}: {w['warning']}")
    return "\n".join(lines)

