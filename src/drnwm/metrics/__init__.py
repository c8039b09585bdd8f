"""Image metrics callable on frames as people hold them (uint8 (H, W, 3) arrays, PIL images,
[-1, 1] tensors; one frame or a batch), for notebooks:

    import drnwm
    drnwm.metrics.psnr(pred, true)            # dB per frame (capped at 50 dB)
    drnwm.metrics.ssim(pred, true)
    drnwm.metrics.lpips(pred, true, backbone="alexnet.pth")   # AlexNet backbone from a local file

Each returns a float for one pair of frames, else a numpy array with one value per pair. The
tensor implementations (used by `drnwm eval` and the planners' costs) are in
`drnwm.metrics.perceptual`.
"""

from __future__ import annotations

import numpy as np

from drnwm.errors import ConfigError
from drnwm.metrics import perceptual
from drnwm.utils.images import as_images

_LPIPS: dict = {}


def _pair(pred, target):
    p, t = as_images(pred), as_images(target)
    single = p.ndim == 3 and t.ndim == 3
    p, t = (p[None] if p.ndim == 3 else p), (t[None] if t.ndim == 3 else t)
    if p.shape[-2:] != t.shape[-2:]:
        raise ConfigError(f"pred frames are {tuple(p.shape[-2:])} (H, W) but target frames {tuple(t.shape[-2:])}")
    return p, t.expand_as(p), single


def _out(values, single: bool):
    v = np.asarray(values.detach().cpu() if hasattr(values, "detach") else values, dtype=np.float64)
    return float(v[0]) if single else v


def psnr(pred, target):
    """PSNR in dB on [0, 1] images, per frame (capped at `perceptual.PSNR_CAP_DB`)."""
    p, t, single = _pair(pred, target)
    return _out(perceptual.psnr(p, t), single)


def ssim(pred, target):
    """SSIM (Gaussian window 11, sigma 1.5), per frame."""
    p, t, single = _pair(pred, target)
    return _out(perceptual.ssim(p, t), single)


def mse(pred, target):
    """Mean squared error in [-1, 1] pixel units, per frame."""
    p, t, single = _pair(pred, target)
    return _out(((p - t) ** 2).flatten(1).mean(1), single)


def lpips(pred, target, backbone=None, device: str = "cpu"):
    """LPIPS (AlexNet, v0.1) per frame; `backbone` = local AlexNet weights file (else
    $DRNWM_LPIPS_BACKBONE); a MissingWeightsError says how to get it when there is none."""
    key = (str(backbone), str(device))
    if key not in _LPIPS:
        _LPIPS[key] = perceptual.LPIPSMetric(backbone, device=device)
    p, t, single = _pair(pred, target)
    return _out(_LPIPS[key](p, t), single)


__all__ = ["lpips", "mse", "perceptual", "psnr", "ssim"]
