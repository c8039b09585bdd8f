"""Validate a GNM-format dataset and list every problem, with the trajectory and frame named."""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from tqdm import tqdm

from drnwm.data.actions import action_between
from drnwm.data.config import DatasetConfig
from drnwm.data.gnm import frame_mode_problem, noncanonical_frame_names, to_rgb
from drnwm.utils.io import NotRegularFileError, open_regular
from drnwm.data.layout import (CAMERA_FILE, FRAME_FILE_RE, POSE_FILE, SPLITS_DIR, TRAJ_NAMES_FILE, read_poses,
                               read_traj_names)
from drnwm.errors import ConfigError, DataError, UnsafePickleError

# Problem kinds (stable names; tests and scripts match on them)
KINDS = (
    "missing_pose_file", "unsafe_pickle", "malformed_pose_file", "bad_pose_shape", "nonfinite_pose",
    "missing_frame", "unreadable_frame", "undecodable_frame", "length_mismatch", "too_short",
    "missing_split_traj", "bad_split_file", "bad_camera_json", "empty_dataset", "unsupported_frame_mode",
    "absurd_pose_step", "nonfinite_action", "ambiguous_frame_name",
)
MAX_LISTED = 20  # problems of one kind listed per trajectory; the rest are summarised in one more


@dataclass(frozen=True)
class Problem:
    kind: str
    traj: str | None
    frame: int | None
    message: str

    def __str__(self) -> str:
        where = self.traj or "-"
        if self.frame is not None:
            where += f" frame {self.frame}"
        return f"[{self.kind}] {where}: {self.message}"


def _check_frames(tdir: Path, traj: str, n_poses: int | None, decode: bool) -> list[Problem]:
    out: list[Problem] = []
    try:
        names = [name for name in os.listdir(tdir) if FRAME_FILE_RE.match(name)]
    except OSError as e:
        return [Problem("unreadable_frame", traj, None, f"cannot list folder: {e}")]
    odd = noncanonical_frame_names(names)
    canonical = {int(n[:-4]) for n in names if n not in set(odd)}
    for name in odd[:MAX_LISTED]:  # the reader opens f"{i}.jpg": 05.jpg is ignored or a duplicate of 5.jpg
        i = int(name[:-4])
        also = f" beside {i}.jpg" if i in canonical else f" (frame {i} is read from {i}.jpg)"
        out.append(Problem("ambiguous_frame_name", traj, i, f"{tdir / name}: not named <i>.jpg{also}; the dataset "
                           "reader refuses this trajectory until it is renamed or removed"))
    if len(odd) > MAX_LISTED:
        out.append(Problem("ambiguous_frame_name", traj, None, f"... and {len(odd) - MAX_LISTED} more such files"))
    present = canonical
    n = n_poses if n_poses is not None else (max(present) + 1 if present else 0)
    n_missing = n - sum(1 for i in present if i < n)
    listed = 0
    for i in range(n):  # stops after MAX_LISTED: a frame named 100000000000.jpg must not list 10**11 problems
        if listed >= MAX_LISTED:
            break
        if i not in present:
            out.append(Problem("missing_frame", traj, i, f"{tdir / f'{i}.jpg'} does not exist"))
            listed += 1
    if n_missing > listed:
        out.append(Problem("missing_frame", traj, None, f"... and {n_missing - listed} more missing frame(s) "
                           f"({n_missing} of frames 0..{n - 1}; the highest frame present is {max(present) if present else 'none'})"))
    extra = sorted(i for i in present if i >= n)
    if n_poses is not None and (len(present) != n_poses or extra):
        out.append(Problem("length_mismatch", traj, None, f"{len(present)} frames but {n_poses} poses"
                           + (f" (frames beyond the poses: {extra[:5]}{' ...' if len(extra) > 5 else ''})" if extra else "")))
    for i in sorted(present):
        path = tdir / f"{i}.jpg"
        try:
            with open_regular(path) as f, Image.open(f) as im:
                if decode:
                    im.load()
                    to_rgb(im, str(path))  # the reader's conversion: a refused mode is a problem here too
                else:
                    if (why := frame_mode_problem(im.mode)) is not None:
                        raise DataError(f"{path}: {why}")
                    im.verify()
        except NotRegularFileError as e:  # a FIFO named 5.jpg: refused without reading (it would block)
            out.append(Problem("unreadable_frame", traj, i, str(e)))
        except DataError as e:
            out.append(Problem("unsupported_frame_mode", traj, i, str(e)))
        except Image.DecompressionBombError as e:
            out.append(Problem("undecodable_frame", traj, i, f"{path}: too large to decode ({e})"))
        except PermissionError as e:
            out.append(Problem("unreadable_frame", traj, i, f"{path}: {e}"))
        except (OSError, SyntaxError, ValueError) as e:
            kind = "unreadable_frame" if isinstance(e, (IsADirectoryError,)) else "undecodable_frame"
            out.append(Problem(kind, traj, i, f"{path}: {e}"))
    return out


MAX_STEP_M = 100.0  # default bound on the frame-to-frame translation (metres): far beyond any robot or car


def _check_motion(traj: str, poses: np.ndarray, max_step: float, spacing: float | None,
                  horizon: int | None) -> list[Problem]:
    """Finite but physically absurd poses: steps beyond `max_step` metres, and actions (as training
    computes them, in float32) that are not finite, between neighbours and `horizon` frames apart."""
    out: list[Problem] = []
    if len(poses) < 2:
        return out
    with np.errstate(over="ignore", invalid="ignore"):
        d = np.diff(poses[:, :2], axis=0)
        step = np.hypot(d[:, 0], d[:, 1])
    bad = np.flatnonzero(~(step <= max_step))  # also catches inf / NaN from an overflowing difference
    if bad.size:
        i = int(bad[0])
        out.append(Problem("absurd_pose_step", traj, i + 1,
                           f"{bad.size} pose step(s) longer than {max_step:g} m (first: frame {i} -> {i + 1}, "
                           f"{step[i]:.3g} m); pass a larger --max-step if the poses really move that far"))
    if spacing is not None:
        p = torch.from_numpy(np.ascontiguousarray(poses, dtype=np.float64))
        for k in sorted({1, max(1, min(horizon or 1, len(poses) - 1))}):
            a = action_between(p[:-k], p[k:], spacing).float()
            bad = torch.nonzero(~torch.isfinite(a).all(-1)).flatten()
            if bad.numel():
                i = int(bad[0])
                out.append(Problem("nonfinite_action", traj, i,
                                   f"{bad.numel()} action(s) over {k} frame(s) are not finite (first: frame {i} -> "
                                   f"{i + k}); the poses are too large for the waypoint spacing {spacing:g}"))
                break
    return out


def check_trajectory(root: Path, traj: str, min_length: int, decode: bool = True, max_step: float = MAX_STEP_M,
                     spacing: float | None = None, horizon: int | None = None) -> list[Problem]:
    tdir = root / traj
    out: list[Problem] = []
    n_poses = None
    pkl = tdir / POSE_FILE
    if not pkl.is_file():
        if os.path.lexists(pkl):  # a FIFO / device / folder named traj_data.pkl: not read (a FIFO would block)
            out.append(Problem("malformed_pose_file", traj, None, f"{pkl} is not a regular file; it was not read"))
        else:
            out.append(Problem("missing_pose_file", traj, None, f"{pkl} does not exist"))
    else:
        try:
            poses = read_poses(pkl)  # safe: restricted unpickler
            n_poses = len(poses)
            out += _check_motion(traj, poses, max_step, spacing, horizon)
        except UnsafePickleError as e:
            out.append(Problem("unsafe_pickle", traj, None, str(e)))
        except DataError as e:
            msg = str(e)
            kind = ("nonfinite_pose" if "non-finite" in msg else
                    "bad_pose_shape" if "shape" in msg or "empty trajectory" in msg else "malformed_pose_file")
            frame = None
            if kind == "nonfinite_pose" and (m := re.search(r"frame\(s\) \[(\d+)", msg)):
                frame = int(m.group(1))
            out.append(Problem(kind, traj, frame, msg))
    out += _check_frames(tdir, traj, n_poses, decode)
    if n_poses is not None and n_poses < min_length:
        out.append(Problem("too_short", traj, None, f"{n_poses} frames < context + horizon = {min_length}"))
    return out


def check_dataset(
    root: str | os.PathLike,
    context: int = 4,
    horizon: int = 64,
    splits_dir: str | os.PathLike | None = None,
    decode: bool = True,
    progress: bool = False,
    max_step: float = MAX_STEP_M,
) -> list[Problem]:
    """Every problem found in the dataset at `root` (empty list = clean).

    A trajectory is any non-hidden folder holding a traj_data.pkl or .jpg frames. Frames are
    fully decoded unless decode=False (then only headers are verified). A pose step longer than
    `max_step` metres, or a non-finite action, is a problem.
    """
    if isinstance(max_step, bool) or not isinstance(max_step, (int, float)) or not 0 < max_step < float("inf"):
        raise ConfigError(f"--max-step must be a finite number of metres > 0, got {max_step!r}")
    root = Path(root)
    if not root.is_dir():
        return [Problem("empty_dataset", None, None, f"{root} is not a folder")]
    problems: list[Problem] = []
    spacing = None
    cam = root / CAMERA_FILE
    try:
        spacing = DatasetConfig.from_dir(root).metric_waypoint_spacing
    except (DataError, ConfigError) as e:
        if cam.is_file():
            problems.append(Problem("bad_camera_json", None, None, str(e)))
    trajs = sorted(
        p.name for p in root.iterdir()
        if p.is_dir() and not p.name.startswith(".") and p.name != SPLITS_DIR
        and ((p / POSE_FILE).exists() or any(FRAME_FILE_RE.match(n) for n in os.listdir(p)))
    )
    if not trajs:
        problems.append(Problem("empty_dataset", None, None, f"{root}: no trajectory folders found"))
    for traj in tqdm(trajs, desc="checking", unit="traj", disable=not progress):
        problems += check_trajectory(root, traj, context + horizon, decode, max_step, spacing, horizon)
    split_roots = [root / SPLITS_DIR] + ([Path(splits_dir)] if splits_dir else [])
    on_disk = set(trajs)
    for sroot in split_roots:
        if not sroot.is_dir():
            continue
        for names in sorted(sroot.glob(f"*/{TRAJ_NAMES_FILE}")):
            try:
                listed = read_traj_names(names)
            except DataError as e:
                problems.append(Problem("bad_split_file", None, None, str(e)))
                continue
            for traj in listed:
                if traj not in on_disk:
                    problems.append(Problem("missing_split_traj", traj, None, f"listed in {names} but not in {root}"))
    return problems
