"""Writing a rollout to disk: every frame (PNG), a GIF, a strip PNG and the schedule JSON.

The output folder holds one rollout only: `write_rollout` takes a missing or empty folder, or one
an earlier rollout wrote (recognised by its summary.json), and first removes that rollout's files
(a shorter re-run must not leave the longer run's frames beside a summary that counts fewer); a
folder holding anything else (another command's output, the user's files) is refused, never
emptied (`check_rollout_folder`).
"""

from __future__ import annotations

import io
import json
import os
import re
import stat
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
from PIL import Image, ImageDraw

from drnwm.errors import OutputError
from drnwm.rollout.api import RolloutResult
from drnwm.utils.images import to_uint8
from drnwm.utils.io import atomic_write_bytes, atomic_write_json

STRIP_SECONDS = (1, 2, 4, 8, 16)


def _png_bytes(arr: np.ndarray) -> bytes:
    return iio.imwrite("<bytes>", arr, extension=".png")


def strip_image(result: RolloutResult, fps: int = 4, seconds=STRIP_SECONDS, gap: int = 2, min_height: int = 96,
                labels: bool = True) -> np.ndarray:
    """Ground truth (top row, when known) above prediction (bottom row) at the given seconds, each
    frame enlarged (nearest neighbour) to at least `min_height` px, with the row names on the left
    and the time after the last observation above each column. -> uint8 (H, W, 3)."""
    idx = [s * fps for s in seconds if s * fps in result.indices]
    if not idx:
        idx = [result.indices[-1]]
    pred = [to_uint8(result.frame(i)) for i in idx]
    rows, names = [pred], ["predicted"]
    case = result.case
    if case is not None and case.gt_frames is not None:
        rows.insert(0, [to_uint8(case.gt_frames[i - 1]) for i in idx])
        names.insert(0, "true")
    scale = max(1, -(-min_height // pred[0].shape[0]))
    rows = [[im.repeat(scale, 0).repeat(scale, 1) for im in row] for row in rows]
    h, w = rows[0][0].shape[:2]
    left, top = (64, 14) if labels else (0, 0)
    out = np.full((top + len(rows) * h + (len(rows) - 1) * gap, left + len(idx) * w + (len(idx) - 1) * gap, 3),
                  255, np.uint8)
    for r, row in enumerate(rows):
        for c, im in enumerate(row):
            y, x = top + r * (h + gap), left + c * (w + gap)
            out[y:y + h, x:x + w] = im
    if not labels:
        return out
    img = Image.fromarray(out)
    draw = ImageDraw.Draw(img)
    for c, i in enumerate(idx):
        draw.text((left + c * (w + gap) + 2, 1), f"+{i / fps:g} s", fill=(0, 0, 0))
    for r, name in enumerate(names):
        draw.text((2, top + r * (h + gap) + h // 2 - 5), name, fill=(0, 0, 0))
    return np.asarray(img)


SUMMARY = "summary.json"
FRAMES_DIR = "frames"
ROLLOUT_FILES = ("rollout.gif", "strip.png", "schedule.json", SUMMARY)
_FRAME = re.compile(r"\d{3,}\.png")
_MAX_SUMMARY_BYTES = 64 << 20


def _temp_file(name: str, ours) -> bool:
    """An atomic-write temp file (`.NAME.xxxx.tmp`) of one of our files (a killed write)."""
    m = re.fullmatch(r"\.(.+)\.[^.]+\.tmp", name)
    return bool(m) and ours(m.group(1))


def _regular(path: Path) -> bool:
    try:
        return stat.S_ISREG(os.lstat(path).st_mode)
    except OSError:
        return False


def _earlier_summary(out: Path) -> dict | None:
    """The summary.json of an earlier rollout in `out`, or None when there is none (or it is not one)."""
    path = out / SUMMARY
    if not _regular(path):  # a FIFO or folder named summary.json is never opened
        return None
    try:
        with open(path, "rb") as f:
            data = json.loads(f.read(_MAX_SUMMARY_BYTES + 1))
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict):
        return None
    if data.get("command") == "rollout" or {"frames", "calls", "mode"} <= set(data):  # older rollouts: no "command"
        return data
    return None


def check_rollout_folder(out_dir: str | Path) -> list[Path]:
    """The files of an earlier rollout in `out_dir` (to remove before writing this one); [] for a
    missing or empty folder. OutputError (one line) when it is not a folder, or holds anything that
    is not an earlier rollout's file."""
    out = Path(out_dir)
    if not out.exists() and not out.is_symlink():
        return []
    if not out.is_dir():
        raise OutputError(f"--out {out}: exists and is not a folder")
    try:
        names = sorted(os.listdir(out))
    except OSError as e:
        raise OutputError(f"--out {out}: {e.strerror or e}") from None
    if not names:
        return []
    summary = _earlier_summary(out)
    if summary is None:
        shown = ", ".join(names[:3]) + (f" and {len(names) - 3} more" if len(names) > 3 else "")
        raise OutputError(f"--out {out}: not empty and not an earlier `drnwm rollout` output (no rollout "
                          f"summary.json; it holds {shown}); give an empty folder, a new one, or an earlier "
                          "rollout's folder")
    listed = summary.get("files")
    listed = {f for f in listed if isinstance(f, str) and f == os.path.basename(f) and f not in ("", ".", "..")} \
        if isinstance(listed, list) else set()
    top = (lambda n: n in ROLLOUT_FILES or n in listed)
    stale, foreign = [], []
    for n in names:
        path = out / n
        if n == FRAMES_DIR and path.is_dir() and not path.is_symlink():
            try:
                inner = sorted(os.listdir(path))
            except OSError as e:
                raise OutputError(f"--out {out}: {FRAMES_DIR}/: {e.strerror or e}") from None
            for m in inner:
                ok = _FRAME.fullmatch(m) or _temp_file(m, _FRAME.fullmatch)
                (stale if ok and _regular(path / m) else foreign).append(path / m)
        elif (top(n) or _temp_file(n, top)) and _regular(path):
            stale.append(path)
        else:
            foreign.append(path)
    if foreign:
        rel = [str(p.relative_to(out)) for p in foreign]
        shown = ", ".join(rel[:3]) + (f" and {len(rel) - 3} more" if len(rel) > 3 else "")
        raise OutputError(f"--out {out}: holds an earlier rollout and files `drnwm rollout` did not write "
                          f"({shown}); move them, or give an empty or new folder")
    return stale


def _claim(out: Path) -> None:
    """Take `out` for a new rollout: refuse it (`check_rollout_folder`) or remove the earlier
    rollout's files, after marking the folder as an unfinished rollout (so a removal or a run that
    stops half-way leaves a folder the next rollout still recognises)."""
    stale = check_rollout_folder(out)
    (out / FRAMES_DIR).mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / SUMMARY, {"command": "rollout", "complete": False, "files": [SUMMARY]})
    removed = 0
    for p in stale:
        if p.name == SUMMARY and p.parent == out:
            continue
        try:
            os.unlink(p)
            removed += 1
        except FileNotFoundError:
            pass
        except OSError as e:
            raise OutputError(f"--out {out}: cannot remove the earlier rollout's {p.relative_to(out)} "
                              f"({e.strerror or e})") from None
    if removed:
        print(f"note: {out}: removed {removed} file(s) of an earlier rollout", file=sys.stderr)


def write_rollout(result: RolloutResult, out_dir: str | Path, fps: int = 4, schedule_out: str | Path | None = None,
                  extra: dict | None = None) -> dict:
    """Writes frames/<index>.png, rollout.gif (context then prediction), strip.png,
    schedule.json (and `schedule_out` when given) and summary.json. Returns the summary.
    `out_dir` must be missing, empty or an earlier rollout's folder, whose files are removed
    first (module docstring)."""
    out = Path(out_dir)
    _claim(out)
    for i, img in zip(result.indices, result.frames):
        atomic_write_bytes(out / "frames" / f"{i:03d}.png", _png_bytes(to_uint8(img)))
    seq = []
    if result.case is not None:
        seq += [to_uint8(f) for f in result.case.context]
    seq += [to_uint8(f) for f in result.frames]
    step = result.indices[1] - result.indices[0] if len(result.indices) > 1 else 1
    buf = io.BytesIO()
    iio.imwrite(buf, np.stack(seq), extension=".gif", duration=int(1000 * step / fps), loop=0)
    atomic_write_bytes(out / "rollout.gif", buf.getvalue())
    atomic_write_bytes(out / "strip.png", _png_bytes(strip_image(result, fps)))
    sched = result.schedule.to_dict()
    atomic_write_json(out / "schedule.json", sched)
    files = ["rollout.gif", "strip.png", "schedule.json"]
    if schedule_out:
        atomic_write_json(schedule_out, sched)
        if Path(schedule_out).parent.resolve() == out.resolve():  # ours too: the next rollout may replace it
            files.append(Path(schedule_out).name)
    summary = {"frames": len(result.indices), "calls": len(result.schedule.calls), "wall_s": result.wall_s,
               "mode": result.schedule.mode, "chunk_context": result.schedule.chunk_context}
    if result.case is not None:
        summary.update(traj=result.case.traj, time=result.case.time, case=result.case.case_id)
        if result.case.gt_frames is not None:
            gt = result.case.gt_frames[[i - 1 for i in result.indices]]
            mse = ((result.frames.float() - gt.float()) ** 2).flatten(1).mean(1)
            summary["pixel_mse_per_frame"] = [round(float(v), 6) for v in mse]
    summary.update(extra or {})
    summary.update(command="rollout", complete=True, files=sorted(set(files)) + [SUMMARY])
    atomic_write_json(out / SUMMARY, summary)
    return summary
