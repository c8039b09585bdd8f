"""The notebook API: `predict(context, action, offset)` and `rollout(context, actions, mode)` on
every world model of the package (`InteractiveMixin`: ModelWorldModel, OracleWorldModel,
CopyLastWorldModel). Frames as people hold them (uint8 (H, W, 3) arrays, PIL images, [-1, 1]
tensors) and NWM actions per step go in, uint8 frames come out; both run through
`drnwm.rollout.rollout.rollout_batch` like every command (one inference path).

Actions: NWM's normalised (dx, dy, dyaw) (units="nwm", converted with the world model's
`spacing`), or metres / radians in the robot's current frame (units="metric").
"""

from __future__ import annotations

import torch

from drnwm.data.actions import from_nwm_action
from drnwm.errors import ConfigError
from drnwm.geometry.se2 import se2_compose
from drnwm.rollout.api import RolloutCase, WorldModel
from drnwm.rollout.rollout import build_schedule, rollout_batch
from drnwm.rollout.schedule import ModelCall, RequestSpec, Schedule
from drnwm.utils.images import as_images, to_uint8


def _relative_motion(actions, spacing: float, units: str, one: bool = False) -> torch.Tensor:
    """actions (T, 3), or one (3,) -> relative poses (T, 3) in metres / radians (rows = steps)."""
    try:
        a = torch.as_tensor(actions, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ConfigError(f"actions must be numbers, (T, 3) or (3,): {e}") from None
    shape = tuple(a.shape)
    if a.ndim == 1:
        a = a[None]
    if a.ndim != 2 or a.shape[-1] != 3 or (one and a.shape[0] != 1):
        want = "one action (dx, dy, dyaw)" if one else "actions (T, 3): one (dx, dy, dyaw) row per frame"
        hint = " (transposed? rows are steps)" if a.ndim == 2 and a.shape[0] == 3 and not one else ""
        raise ConfigError(f"give {want}, got shape {shape}{hint}")
    bad = torch.nonzero(~torch.isfinite(a).all(-1)).flatten().tolist()
    if bad:  # NaN / inf motion reaches the model as NaN and comes out as black frames
        raise ConfigError(f"action(s) {bad[:8]} hold NaN/inf values: every action must be finite")
    if units == "metric":
        return a
    if units == "nwm":
        return from_nwm_action(a, spacing)
    raise ConfigError(f"units must be 'nwm' (NWM's normalised actions) or 'metric' (metres, radians), got {units!r}")


def _context_poses(poses, n: int) -> torch.Tensor:
    """World poses of the n context frames: (n, 3), one (x, y, yaw) row per frame (a (3,) pose when
    n = 1). A (3, n) array is refused as transposed; a square (3, 3) one is read as rows = frames."""
    try:
        p = torch.as_tensor(poses, dtype=torch.float64)
    except (TypeError, ValueError, RuntimeError) as e:
        raise ConfigError(f"poses must be numbers, ({n}, 3): {e}") from None
    if n == 1 and p.shape == (3,):
        p = p[None]
    if tuple(p.shape) != (n, 3):
        hint = " (transposed? give one (x, y, yaw) row per frame)" if tuple(p.shape) == (3, n) else ""
        raise ConfigError(f"poses must be ({n}, 3) for {n} context frame(s), got shape {tuple(p.shape)}{hint}")
    if not bool(torch.isfinite(p).all()):
        raise ConfigError("poses hold NaN/inf values: every context pose must be finite")
    return p


def world_model_context(world_model) -> int | None:
    """How many context frames `world_model` takes, or None when it takes any number (the oracle,
    copy-last). The one owner of that number: the network's own context size (its checkpoint's
    config, `model.cfg.context_size`), which it refuses any other count than; a composite (anchors
    from one model, chunks from another) takes what both take. Commands feed a world model without
    one the dataset's context size (`drnwm.rollout.factory.context_frames`)."""
    attrs = getattr(world_model, "__dict__", {})
    parts = [attrs[k] for k in ("anchor_model", "chunk_model") if k in attrs]
    if parts:
        counts = {int(n) for n in (getattr(p, "num_context", None) for p in parts) if n is not None}
        if len(counts) > 1:
            raise ConfigError(f"the anchor model and the chunk model take different numbers of context frames "
                              f"({sorted(counts)}): pair models trained with the same context size")
        return counts.pop() if counts else None
    cfg = getattr(attrs.get("model"), "cfg", None)
    n = getattr(cfg, "context_size", None)
    return None if n is None else int(n)


def _api_case(world_model, context, poses, future_poses_fn) -> RolloutCase:
    ctx = as_images(context)
    if ctx.ndim == 3:
        ctx = ctx[None]
    if not bool(torch.isfinite(ctx).all()):
        raise ConfigError("the context frames hold NaN/inf values")
    size = getattr(world_model, "image_size", None)
    if size is not None and tuple(ctx.shape[-2:]) != tuple(size):
        raise ConfigError(f"the world model takes {size[0]} x {size[1]} frames, but the context frames are "
                          f"{ctx.shape[-2]} x {ctx.shape[-1]}")
    n = ctx.shape[0]
    want = getattr(world_model, "num_context", None)
    if want is not None and n != want:
        raise ConfigError(f"the world model takes {want} context frame(s) (its checkpoint's context size), "
                          f"but {n} were given: pass the last {want} observation(s)"
                          + (f", e.g. context[-{want}:]" if n > want else ""))
    # without poses only the last observation's pose matters to a model: put it at the origin
    ctx_poses = torch.zeros(n, 3, dtype=torch.float64) if poses is None else _context_poses(poses, n)
    case = RolloutCase(context=ctx, context_poses=ctx_poses, future_poses=future_poses_fn(ctx_poses[-1]))
    bad = case.nonfinite_motion(getattr(world_model, "spacing", 0.25))
    if bad:  # finite but huge: inf as the model's float32 action
        raise ConfigError(f"the motion to frame(s) {bad[:8]} overflows a model's float32 action: the actions or "
                          "poses are too large")
    return case


def _whole(value, name: str) -> int:
    try:
        ok = not isinstance(value, bool) and int(value) == value
    except (TypeError, ValueError, OverflowError):
        ok = False
    if not ok:
        raise ConfigError(f"{name} must be a whole number of frames, got {value!r}")
    return int(value)


def predict_frame(world_model: WorldModel, context, action, offset: int = 1, *, units: str = "nwm",
                  poses=None, seed: int = 0):
    """One-shot prediction (NWM's "time" protocol): the frame `offset` frames after the last context
    frame, whose pose relative to it is `action` (NWM's normalised action of that frame, or
    metres / radians with units="metric"). -> uint8 (H, W, 3)."""
    offset = _whole(offset, "offset")
    if offset < 1:
        raise ConfigError(f"offset is in frames after the last context frame (>= 1), got {offset}")
    rel = _relative_motion(action, getattr(world_model, "spacing", 0.25), units, one=True).reshape(3)
    case = _api_case(world_model, context, poses,
                     lambda p0: se2_compose(p0, rel)[None].expand(offset, 3).clone())
    n = case.num_context
    sched = Schedule("time", offset, n, [ModelCall("anchor", [RequestSpec([offset], list(range(-n + 1, 1)), None)])])
    res = rollout_batch(world_model, [case], sched, seed=seed)[0]
    return to_uint8(res.frame(offset))


def rollout_actions(world_model: WorldModel, context, actions, mode: str = "ar", *, units: str = "nwm",
                    poses=None, seed: int = 0, step: int = 1, interval: int | None = None,
                    chunk_context: str = "rolling", return_indices: bool = False):
    """Roll out one action per frame (each the motion of that frame in the robot's current frame:
    NWM's normalised per-step action, or metres / radians with units="metric"), composed in SE(2).

    -> uint8 (T, H, W, 3), one frame per action; with return_indices=True, (frames, indices):
    frames[i] is frame indices[i], i.e. the frame after action number indices[i] (1-based).
    step s > 1 (mode "ar"; NWM's 1 fps eval is s = 4) jumps s frames per model call, so it predicts
    frames s, 2s, ..., T only: it needs return_indices=True and T a multiple of s (ConfigError
    otherwise: no frame may be missing unannounced). interval: mode "anchor" only (default 4).
    actions: (T, 3), one row per frame (a (3, 3) array is read that way too).
    """
    step = _whole(step, "step")
    deltas = _relative_motion(actions, getattr(world_model, "spacing", 0.25), units)
    T = deltas.shape[0]
    if T < 1:
        raise ConfigError("give at least one action")
    if mode == "anchor" and step != 1:
        raise ConfigError(f"step={step} is the AR rollout's frames per model call; mode='anchor' places its anchors "
                          "every `interval` frames instead")
    if mode == "ar" and interval is not None:
        raise ConfigError("interval is the anchor rollout's anchor spacing; mode='ar' moves `step` frames per call")
    interval = 4 if interval is None else _whole(interval, "interval")
    if mode == "ar" and step > 1:
        if T % step:
            raise ConfigError(f"{T} actions with step={step}: the AR rollout predicts every {step}th frame, so the "
                              f"number of actions must be a multiple of {step} (the last {T % step} would be dropped)")
        if not return_indices:
            raise ConfigError(f"step={step} predicts every {step}th frame only ({T // step} frames for {T} actions): "
                              "pass return_indices=True to get (frames, indices)")

    def future(p0):
        out, p = [], p0
        for d in deltas:
            p = se2_compose(p, d)
            out.append(p)
        return torch.stack(out)

    case = _api_case(world_model, context, poses, future)
    sched = build_schedule(mode, case.horizon, case.num_context, step=step, interval=interval,
                           chunk_context=chunk_context)
    res = rollout_batch(world_model, [case], sched, seed=seed)[0]
    frames = to_uint8(res.frames)
    return (frames, list(res.indices)) if return_indices else frames


class InteractiveMixin:
    """`predict` / `rollout` for a `WorldModel` (see the module docstring)."""

    @property
    def num_context(self) -> int | None:
        """Context frames the world model takes (None: any number); `world_model_context`."""
        return world_model_context(self)

    def predict(self, context, action, offset: int = 1, **kwargs):
        """The frame `offset` frames after context[-1] at relative pose `action`, one shot.
        -> uint8 (H, W, 3). kwargs: units, poses (world poses of the context), seed."""
        return predict_frame(self, context, action, offset, **kwargs)

    def rollout(self, context, actions, mode: str = "ar", **kwargs):
        """One frame per action (one action per frame), `mode` ar | anchor. -> uint8 (T, H, W, 3),
        or (frames, frame indices) with return_indices=True (required with step > 1: see
        `rollout_actions`). kwargs: units, poses, seed, step, interval, chunk_context, return_indices."""
        return rollout_actions(self, context, actions, mode, **kwargs)
