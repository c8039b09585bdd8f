"""NWM-compatible action parametrisation (docs/conventions.md, "Relative motion and actions").

action = (dx, dy) of the target in the reference frame / metric_waypoint_spacing, min-max
normalised to [-1, 1] with min (-2.5, -4) and max (5, 4); dyaw wrapped, not normalised.
"""

from __future__ import annotations

import torch

from drnwm.geometry.se2 import relative_pose, wrap_angle

REL_T_SCALE = 128  # rel_t = offset in frames / 128 (NWM)
ACTION_MIN = (-2.5, -4.0)
ACTION_MAX = (5.0, 4.0)


def _bounds(like: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    lo = torch.tensor(ACTION_MIN, dtype=like.dtype, device=like.device)
    hi = torch.tensor(ACTION_MAX, dtype=like.dtype, device=like.device)
    return lo, hi


def nwm_action(rel_pose: torch.Tensor, spacing: float) -> torch.Tensor:
    """rel_pose (..., 3) metres/radians in the reference frame -> action (..., 3)."""
    lo, hi = _bounds(rel_pose)
    xy = rel_pose[..., :2] / spacing
    xy = 2 * (xy - lo) / (hi - lo) - 1
    return torch.cat([xy, wrap_angle(rel_pose[..., 2:3])], -1)


def from_nwm_action(action: torch.Tensor, spacing: float) -> torch.Tensor:
    """Inverse of `nwm_action`: action (..., 3) -> relative pose (..., 3) in metres/radians."""
    lo, hi = _bounds(action)
    xy = (action[..., :2] + 1) / 2 * (hi - lo) + lo
    return torch.cat([xy * spacing, wrap_angle(action[..., 2:3])], -1)


def model_inputs(rel_pose: torch.Tensor, offsets, spacing: float, rel_t_scale: float = REL_T_SCALE) -> tuple[torch.Tensor, torch.Tensor]:
    """The one input contract of CDiT / AC-DiT conditioning, used by the training samples and by
    `ModelWorldModel` alike: relative poses (..., 3) of the targets in the reference frame (metres,
    radians) and their offsets (...,) in frames from the reference -> (actions (..., 3) float32,
    rel_t (...,) float32 = offsets / rel_t_scale). For AC-DiT's inverse conditioning pass the
    targets' poses in the anchor's frame and their (negative) offsets from the anchor.
    """
    if spacing <= 0:
        raise ValueError(f"metric waypoint spacing must be > 0, got {spacing}")
    offsets = torch.as_tensor(offsets, dtype=torch.float64)
    return nwm_action(rel_pose.double(), spacing).float(), (offsets / float(rel_t_scale)).float()


def action_between(reference: torch.Tensor, target: torch.Tensor, spacing: float) -> torch.Tensor:
    """Action of pose `target` (..., 3) seen from pose `reference` (..., 3) (composed SE(2))."""
    return nwm_action(relative_pose(reference, target), spacing)
