"""ROS1 bags -> GNM trajectories, with the pure-Python `rosbags` reader (no ROS install).

Semantics follow GNM's process_bags.py (visualnav-transformer), re-implemented:
- topics: the first topic of the dataset's list that has messages in the bag;
- 4 Hz: ticks every 0.25 s (bag record time) from the moment both an image and an odometry
  message have arrived; each tick takes the most recent image and the most recent odometry at or
  before it. A tick whose latest image or odometry is older than `max_gap` s, or whose image does
  not decode, is a gap: trajectories are cut there (no invented frames). Across a gap no ticks are
  generated: one stale tick marks it and the 0.25 s grid resumes at the next message, so a jump
  in record time (a paused recording, sim time mixed with wall time: days to decades) costs one
  tick, not one per 0.25 s of the jump;
- yaw from the orientation quaternion (rotation about z) plus the dataset's offset, wrapped;
- cut where the robot does not move forward (GNM's `filter_backwards`: forward displacement in
  the robot frame below 1e-5 m), drop pieces shorter than `min_frames`;
- names `<bag's folder>_<bag stem>_<i>` as GNM (i counts the kept pieces).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np
from rosbags.rosbag1 import Reader
from rosbags.typesys import Stores, get_typestore

from drnwm.data.ingest.common import (
    FPS,
    ImageOptions,
    InputSkipped,
    Trajectory,
    dataset_meta,
    decode_encoded_image,
    forward_steps,
    process_image,
    run_import,
    split_segments,
    wrap_angle,
)
from drnwm.errors import ConfigError


@dataclass(frozen=True)
class BagPreset:
    odom_topics: tuple[str, ...]
    image_topics: tuple[str, ...]
    yaw_offset: float
    crop: bool  # centre-crop to the output aspect (False: squash, as GNM resized TartanDrive)
    spacing: float | None  # NWM's metric_waypoint_spacing (m)


PRESETS: dict[str, BagPreset] = {
    "tartan_drive": BagPreset(("/odometry/filtered_odom",), ("/multisense/left/image_rect_color",),
                              math.pi / 2, crop=False, spacing=0.72),
    "scand": BagPreset(("/odom", "/jackal_velocity_controller/odom"),
                       ("/image_raw/compressed", "/camera/rgb/image_raw/compressed"), 0.0, crop=True, spacing=0.38),
    "sacson": BagPreset(("/odometry",), ("/fisheye_image/compressed",), 0.0, crop=True, spacing=0.255),
}
DATASETS = (*PRESETS, "custom")
MAX_GAP_LIMIT = 60.0  # s: --max-gap above this would carry one image / pose over a minute of 4 Hz frames

ODOM_TYPES = ("nav_msgs/msg/Odometry",)
IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")


def quat_to_yaw(x: np.ndarray, y: np.ndarray, z: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Rotation about z (rad, counter-clockwise) of unit quaternions; any shape, broadcast."""
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def raw_image_to_bgr(msg) -> np.ndarray:
    """sensor_msgs/Image (rgb8, bgr8, rgba8, bgra8, mono8, mono16) -> (H, W, 3) uint8 BGR."""
    enc = msg.encoding.lower()
    channels = {"rgb8": 3, "bgr8": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1, "8uc3": 3, "mono16": 1}
    if enc not in channels:
        raise ValueError(f"unsupported image encoding {msg.encoding!r}")
    h, w, c = int(msg.height), int(msg.width), channels[enc]
    itemsize = 2 if enc == "mono16" else 1
    data = np.asarray(msg.data, dtype=np.uint8).ravel()
    step = int(msg.step) or w * c * itemsize
    if h == 0 or w == 0 or step < w * c * itemsize or data.size < step * h:
        raise ValueError(f"image data of {data.size} bytes does not hold {h}x{w} {msg.encoding} (step {step})")
    rows = data[: step * h].reshape(h, step)[:, : w * c * itemsize]
    if enc == "mono16":
        dt = np.dtype(">u2" if msg.is_bigendian else "<u2")
        img = (rows.copy().view(dt).reshape(h, w) >> 8).astype(np.uint8)
        return cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    img = rows.reshape(h, w, c)
    conv = {"rgb8": cv2.COLOR_RGB2BGR, "rgba8": cv2.COLOR_RGBA2BGR, "bgra8": cv2.COLOR_BGRA2BGR,
            "mono8": cv2.COLOR_GRAY2BGR, "8uc1": cv2.COLOR_GRAY2BGR}
    return cv2.cvtColor(img, conv[enc]) if enc in conv else np.ascontiguousarray(img)


def _pick_topic(connections, wanted: Sequence[str], types: Sequence[str], counts: dict[str, int]):
    for topic in wanted:
        conns = [c for c in connections if c.topic == topic]
        if conns and counts.get(topic, 0) > 0:
            bad = [c.msgtype for c in conns if c.msgtype not in types]
            if bad:
                raise InputSkipped(f"topic {topic} has type {bad[0]}, expected one of {', '.join(types)}")
            return topic, conns
    return None, []


def read_bag(path: Path, options: dict) -> tuple[list[np.ndarray], np.ndarray, np.ndarray, np.ndarray, list[str]]:
    """One bag -> per 4 Hz tick: images (BGR, None at gaps), position (T, 2), yaw (T,), valid (T,)."""
    typestore = get_typestore(Stores.ROS1_NOETIC)
    warnings: list[str] = []
    try:
        reader = Reader(path)
        reader.open()
    except Exception as e:
        raise InputSkipped(f"not a readable ROS1 bag ({type(e).__name__}: {e})") from e
    try:
        counts: dict[str, int] = {}
        for c in reader.connections:
            counts[c.topic] = counts.get(c.topic, 0) + c.msgcount
        odom_topic, odom_conns = _pick_topic(reader.connections, options["odom_topics"], ODOM_TYPES, counts)
        image_topic, image_conns = _pick_topic(reader.connections, options["image_topics"], IMAGE_TYPES, counts)
        have = ", ".join(sorted(counts)) or "none"
        if odom_topic is None:
            raise InputSkipped(f"no odometry topic with messages (looked for {', '.join(options['odom_topics'])}; bag has {have})")
        if image_topic is None:
            raise InputSkipped(f"no image topic with messages (looked for {', '.join(options['image_topics'])}; bag has {have})")
        odom_ids = {c.id for c in odom_conns}
        period = int(round(1e9 / options["rate"]))
        max_gap = int(round(options["max_gap"] * 1e9))

        latest_img: tuple[int, bytes, str] | None = None  # (stamp, raw, msgtype)
        latest_odom: tuple[int, bytes, str] | None = None
        next_tick: int | None = None
        ticks: list[tuple[int, tuple, tuple]] = []
        gap_marked = False  # the last tick appended is a stale one marking a gap
        n_gaps, widest = 0, (0, 0)  # gaps skipped, (length ns, where ns) of the widest

        def emit_until(t: int) -> None:
            """Ticks of the grid before `t`, with the latest image and odometry. Once those are
            older than max_gap every further tick before `t` is stale (nothing new arrives before
            t): one stale tick marks the gap (it cuts the trajectory as any stale tick does) and
            the grid jumps to its first tick at or after t, without generating the ticks between."""
            nonlocal next_tick, gap_marked, n_gaps, widest
            while next_tick is not None and next_tick < t:
                if next_tick - min(latest_img[0], latest_odom[0]) > max_gap:
                    if not gap_marked:
                        ticks.append((next_tick, latest_img, latest_odom))
                        gap_marked = True
                        n_gaps += 1
                    skipped = -(-(t - next_tick) // period)  # grid ticks left before t (>= 1)
                    widest = max(widest, (t - min(latest_img[0], latest_odom[0]), next_tick))
                    next_tick += skipped * period
                    return
                ticks.append((next_tick, latest_img, latest_odom))
                gap_marked = False
                next_tick += period

        last_t = None
        for conn, t, raw in reader.messages(connections=[*odom_conns, *image_conns]):
            emit_until(t)
            if conn.id in odom_ids:
                latest_odom = (t, bytes(raw), conn.msgtype)
            else:
                latest_img = (t, bytes(raw), conn.msgtype)
            if next_tick is None and latest_img is not None and latest_odom is not None:
                next_tick = t
            last_t = t
        if last_t is not None:
            emit_until(last_t + 1)  # ticks at or before the last message
        if n_gaps:
            warnings.append(f"{n_gaps} gap(s) longer than --max-gap {options['max_gap']:g} s with no new image or "
                            f"odometry (widest {widest[0] / 1e9:.6g} s, at t={widest[1]} ns); trajectories cut "
                            "there, no frames generated across them")
    except InputSkipped:
        raise
    except Exception as e:
        raise InputSkipped(f"cannot read bag ({type(e).__name__}: {e})") from e
    finally:
        reader.close()

    n = len(ticks)
    images: list[np.ndarray | None] = [None] * n
    position = np.zeros((n, 2))
    yaw = np.zeros(n)
    valid = np.zeros(n, dtype=bool)
    cache: dict[int, np.ndarray | None] = {}
    n_bad = 0
    first_bad = ""
    for k, (tick, img, odom) in enumerate(ticks):
        if tick - img[0] > max_gap or tick - odom[0] > max_gap:
            continue
        try:
            msg = typestore.deserialize_ros1(odom[1], odom[2])
            p, q = msg.pose.pose.position, msg.pose.pose.orientation
            position[k] = (p.x, p.y)
            yaw[k] = quat_to_yaw(q.x, q.y, q.z, q.w) + options["yaw_offset"]
        except Exception as e:
            warnings.append(f"odometry message at t={odom[0]} ns undecodable ({type(e).__name__}: {e})")
            continue
        if not (np.isfinite(position[k]).all() and np.isfinite(yaw[k])):
            continue
        if img[0] not in cache:
            try:
                m = typestore.deserialize_ros1(img[1], img[2])
                if img[2].endswith("CompressedImage"):
                    cache[img[0]] = decode_encoded_image(np.asarray(m.data, dtype=np.uint8))
                else:
                    cache[img[0]] = raw_image_to_bgr(m)
            except Exception as e:
                cache[img[0]] = None
                n_bad += 1
                first_bad = first_bad or f"t={img[0]} ns: {type(e).__name__}: {e}"
        images[k] = cache[img[0]]
        valid[k] = images[k] is not None
    if n_bad:
        warnings.append(f"{n_bad} undecodable image message(s) on {image_topic} (first {first_bad}); trajectories cut there")
    return images, position, wrap_angle(yaw), valid, warnings


def rosbag_worker(path: Path, base: str, options: dict) -> tuple[list[Trajectory], list[str]]:
    opts = ImageOptions(**options["image"])
    images, position, yaw, valid, warnings = read_bag(path, options)
    if len(images) == 0:
        raise InputSkipped("no tick with both an image and odometry")
    steps = valid[:-1] & valid[1:] & forward_steps(position, yaw, options["forward_eps"])
    trajs = []
    for start, stop in split_segments(steps, options["min_frames"]):
        jpegs = [process_image(images[k], opts) for k in range(start, stop)]
        trajs.append(Trajectory(f"{base}_{len(trajs)}", jpegs, position[start:stop].copy(), yaw[start:stop].copy()))
    return trajs, warnings


def _finite(flag: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{flag} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ConfigError(f"{flag} must be a finite number, got {value!r}")
    return v


def _positive_finite(flag: str, value, upper: float | None = None) -> float:
    """`value` as a float if finite and > 0 (and <= upper); ConfigError naming `flag` otherwise."""
    v = _finite(flag, value)
    if v <= 0:
        raise ConfigError(f"{flag} must be > 0, got {value!r}")
    if upper is not None and v > upper:
        raise ConfigError(f"{flag} must be at most {upper:g} s, got {value!r}")
    return v


def bag_inputs(raw: Sequence[str | os.PathLike]) -> list[tuple[Path, str]]:
    """Bag files and folders (searched recursively for *.bag) -> (path, base trajectory name)."""
    files: list[Path] = []
    for item in raw:
        p = Path(item)
        files += sorted(q for q in p.rglob("*.bag") if q.is_file()) if p.is_dir() else [p]
    return [(f, f"{f.resolve().parent.name}_{f.stem}") for f in files]


def import_rosbags(
    bags: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    dataset: str = "custom",
    odom_topics: Sequence[str] | None = None,
    image_topics: Sequence[str] | None = None,
    yaw_offset: float | None = None,
    crop: bool | None = None,
    spacing: float | None = None,
    size: tuple[int, int] = (320, 240),
    workers: int = 1,
    min_frames: int = 8,
    rate: float = FPS,
    max_gap: float = 1.0,
    forward_eps: float = 1e-5,
    progress: bool = True,
    overwrite_camera: bool = False,
) -> dict:
    """Import ROS1 bags (or folders of them) into OUT_DIR with a dataset preset or custom topics.
    An OUT_DIR/camera.json with other settings is a DataError unless `overwrite_camera`."""
    if dataset not in DATASETS:
        raise ConfigError(f"unknown --dataset {dataset!r}; one of {', '.join(DATASETS)}")
    preset = PRESETS.get(dataset, BagPreset((), (), 0.0, crop=True, spacing=None))
    odom = tuple(odom_topics) if odom_topics else preset.odom_topics
    image = tuple(image_topics) if image_topics else preset.image_topics
    if not odom or not image:
        raise ConfigError("--dataset custom needs --odom-topic and --image-topic")
    if min_frames < 2:
        raise ConfigError("--min-frames must be at least 2")
    spacing = _positive_finite("--spacing", spacing) if spacing is not None else None
    max_gap = _positive_finite("--max-gap", max_gap, MAX_GAP_LIMIT)
    rate = _positive_finite("rate", rate)
    forward_eps = _finite("forward_eps", forward_eps)
    yaw_offset = _finite("--yaw-offset", yaw_offset) if yaw_offset is not None else None
    options = {
        "odom_topics": list(odom),
        "image_topics": list(image),
        "yaw_offset": float(preset.yaw_offset if yaw_offset is None else yaw_offset),
        "image": {"width": size[0], "height": size[1], "crop": bool(preset.crop if crop is None else crop)},
        "min_frames": int(min_frames),
        "rate": float(rate),
        "max_gap": float(max_gap),
        "forward_eps": float(forward_eps),
    }
    inputs = bag_inputs(bags)
    meta = dataset_meta(dataset, spacing if spacing is not None else preset.spacing)
    return run_import(rosbag_worker, inputs, out_dir, options, workers, dataset, progress, meta=meta,
                      overwrite_camera=overwrite_camera)
