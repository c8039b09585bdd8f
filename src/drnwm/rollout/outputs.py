"""Writing a rollout to disk: every frame (PNG), a GIF, a strip PNG and the schedule JSON."""

from __future__ import annotations

import io
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import torch
from PIL import Image, ImageDraw

from drnwm.rollout.api import RolloutResult
from drnwm.utils.io import atomic_write_bytes, atomic_write_json

STRIP_SECONDS = (1, 2, 4, 8, 16)


def to_uint8(img: torch.Tensor) -> np.ndarray:
    """(3, H, W) in [-1, 1] -> (H, W, 3) uint8."""
    return ((img.detach().float().cpu().clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).permute(1, 2, 0).numpy()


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


def write_rollout(result: RolloutResult, out_dir: str | Path, fps: int = 4, schedule_out: str | Path | None = None,
                  extra: dict | None = None) -> dict:
    """Writes frames/<index>.png, rollout.gif (context then prediction), strip.png,
    schedule.json (and `schedule_out` when given) and summary.json. Returns the summary."""
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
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
    if schedule_out:
        atomic_write_json(schedule_out, sched)
    summary = {"frames": len(result.indices), "calls": len(result.schedule.calls), "wall_s": result.wall_s,
               "mode": result.schedule.mode, "chunk_context": result.schedule.chunk_context}
    if result.case is not None:
        summary.update(traj=result.case.traj, time=result.case.time, case=result.case.case_id)
        if result.case.gt_frames is not None:
            gt = result.case.gt_frames[[i - 1 for i in result.indices]]
            mse = ((result.frames.float() - gt.float()) ** 2).flatten(1).mean(1)
            summary["pixel_mse_per_frame"] = [round(float(v), 6) for v in mse]
    summary.update(extra or {})
    atomic_write_json(out / "summary.json", summary)
    return summary
