"""Trajectory metrics exactly as the paper's appendix "Metrics" defines them.

For predicted positions p_hat_t and true positions p_t, t = 1..T (the start, t = 0, is shared and
not counted):
    ATE = 1/T sum_{t=1}^{T} ||p_hat_t - p_t||
    FDE = ||p_hat_T - p_T||
    RPE = 1/(T-1) sum_{t=2}^{T} ||(p_hat_t - p_hat_{t-1}) - (p_t - p_{t-1})||
Positions are world-frame metres; "waypoint units" divide by the dataset's
metric_waypoint_spacing (NWM reports planning errors in those units).
"""

from __future__ import annotations

import torch

from drnwm.errors import ConfigError


def _positions(x: torch.Tensor) -> torch.Tensor:
    if x.shape[-1] not in (2, 3):
        raise ConfigError(f"trajectories must be (..., T, 2) positions or (..., T, 3) poses, got {tuple(x.shape)}")
    return x[..., :2].double()


def ate(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(..., T, 2|3), (..., T, 2|3) -> (...)."""
    return (_positions(pred) - _positions(gt)).norm(dim=-1).mean(-1)


def fde(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(..., T, 2|3), (..., T, 2|3) -> (...)."""
    return (_positions(pred)[..., -1, :] - _positions(gt)[..., -1, :]).norm(dim=-1)


def rpe(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(..., T, 2|3), (..., T, 2|3) -> (...); needs T >= 2."""
    p, g = _positions(pred), _positions(gt)
    if p.shape[-2] < 2:
        raise ConfigError("RPE needs at least 2 steps")
    return (p.diff(dim=-2) - g.diff(dim=-2)).norm(dim=-1).mean(-1)


def trajectory_metrics(pred: torch.Tensor, gt: torch.Tensor, spacing: float | None = None) -> dict[str, float]:
    """ATE / FDE / RPE in metres (`ate_m`, ...) and, with `spacing`, in waypoint units (`ate_wp`, ...).

    pred, gt: (T, 2|3) for t = 1..T.
    """
    out = {"ate_m": float(ate(pred, gt)), "fde_m": float(fde(pred, gt))}
    if pred.shape[-2] >= 2:
        out["rpe_m"] = float(rpe(pred, gt))
    if spacing:
        out.update({k.replace("_m", "_wp"): v / spacing for k, v in list(out.items())})
    return out
