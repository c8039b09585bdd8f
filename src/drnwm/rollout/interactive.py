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

def _relative_motion(actions, spacing: float, units: str) -> torch.Tensor:
    """actions (..., 3) -> relative poses (..., 3) in metres / radians."""
    a = torch.as_tensor(actions, dtype=torch.float64)
    if a.shape[-1:] != (3,):
        raise ConfigError(f"an action is (dx, dy, dyaw), got shape {tuple(a.shape)}")
    if units == "metric":
        return a
    if units == "nwm":
        return from_nwm_action(a, spacing)
    raise ConfigError(f"units must be 'nwm' (NWM's normalised actions) or 'metric' (metres, radians), got {units!r}")


def _api_case(world_model, context, poses, future_poses_fn) -> RolloutCase:
    ctx = as_images(context)
    if ctx.ndim == 3:
        ctx = ctx[None]
    size = getattr(world_model, "image_size", None)
    if size is not None and tuple(ctx.shape[-2:]) != tuple(size):
        raise ConfigError(f"the world model takes {size[0]} x {size[1]} frames, but the context frames are "
                          f"{ctx.shape[-2]} x {ctx.shape[-1]}")
    n = ctx.shape[0]
    if poses is None:  # only the last observation's pose matters to a model: put it at the origin
        ctx_poses = torch.zeros(n, 3, dtype=torch.float64)
    else:
        ctx_poses = torch.as_tensor(poses, dtype=torch.float64).reshape(-1, 3)
        if ctx_poses.shape[0] != n:
            raise ConfigError(f"{ctx_poses.shape[0]} poses for {n} context frames")
    return RolloutCase(context=ctx, context_poses=ctx_poses, future_poses=future_poses_fn(ctx_poses[-1]))


def predict_frame(world_model: WorldModel, context, action, offset: int = 1, *, units: str = "nwm",
                  poses=None, seed: int = 0):
    """One-shot prediction (NWM's "time" protocol): the frame `offset` frames after the last context
    frame, whose pose relative to it is `action` (NWM's normalised action of that frame, or
    metres / radians with units="metric"). -> uint8 (H, W, 3)."""
    if int(offset) < 1:
        raise ConfigError(f"offset is in frames after the last context frame (>= 1), got {offset}")
    rel = _relative_motion(action, getattr(world_model, "spacing", 0.25), units).reshape(3)
    offset = int(offset)
    case = _api_case(world_model, context, poses,
                     lambda p0: se2_compose(p0, rel)[None].expand(offset, 3).clone())
    n = case.num_context
    sched = Schedule("time", offset, n, [ModelCall("anchor", [RequestSpec([offset], list(range(-n + 1, 1)), None)])])
    res = rollout_batch(world_model, [case], sched, seed=seed)[0]
    return to_uint8(res.frame(offset))


def rollout_actions(world_model: WorldModel, context, actions, mode: str = "ar", *, units: str = "nwm",
                    poses=None, seed: int = 0, step: int = 1, interval: int = 4, chunk_context: str = "rolling"):
    """Roll out one action per frame (each the motion of that frame in the robot's current frame:
    NWM's normalised per-step action, or metres / radians with units="metric"), composed in SE(2).
    -> uint8 (T, H, W, 3), one frame per action."""
    deltas = _relative_motion(actions, getattr(world_model, "spacing", 0.25), units).reshape(-1, 3)
    if deltas.shape[0] < 1:
        raise ConfigError("give at least one action")

    def future(p0):
        out, p = [], p0
        for d in deltas:
            p = se2_compose(p, d)
            out.append(p)
        return torch.stack(out)

    case = _api_case(world_model, context, poses, future)
    sched = build_schedule(mode, case.horizon, case.num_context, step=step, interval=interval,
                           chunk_context=chunk_context)
    return to_uint8(rollout_batch(world_model, [case], sched, seed=seed)[0].frames)


class InteractiveMixin:
    """`predict` / `rollout` for a `WorldModel` (see the module docstring)."""

    def predict(self, context, action, offset: int = 1, **kwargs):
        """The frame `offset` frames after context[-1] at relative pose `action`, one shot.
        -> uint8 (H, W, 3). kwargs: units, poses (world poses of the context), seed."""
        return predict_frame(self, context, action, offset, **kwargs)

    def rollout(self, context, actions, mode: str = "ar", **kwargs):
        """One frame per action (one action per frame), `mode` ar | anchor. -> uint8 (T, H, W, 3).
        kwargs: units, poses, seed, step, interval, chunk_context."""
        return rollout_actions(self, context, actions, mode, **kwargs)
