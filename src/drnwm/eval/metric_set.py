"""`MetricSet`: the metrics `drnwm eval` can run on this machine, built once and shared by runs.

Each learned metric (LPIPS, DreamSim, the FID Inception) is built from local weights when they are
there, else kept as an `Unavailable` with the reason, which results.json and the report show.
"""

from __future__ import annotations

import importlib.util

import numpy as np
import torch

from drnwm.metrics.perceptual import (DreamSimMetric, InceptionFeatures, LPIPSMetric, Unavailable, feature_distance,
                                      frechet_distance, kernel_inception_distance, map_distance, psnr, ssim,
                                      try_build)


class MetricSet:
    """The metrics that can run here, built once (weights loaded once) and shared across runs."""

    def __init__(self, lpips_backbone=None, lpips_random=False, dreamsim_dir=None, fid=True, device="cpu"):
        self.lpips = try_build(LPIPSMetric, lpips_backbone, random_backbone=lpips_random, device=device)
        self.dreamsim = try_build(DreamSimMetric, dreamsim_dir, device=device)
        self.inception = try_build(InceptionFeatures, device=device) if fid else Unavailable("disabled (--no-fid)")
        self.met3r = Unavailable(_met3r_reason())
        self._gt_feats: dict = {}

    def unavailable(self) -> dict[str, str]:
        out = {}
        for name in ("lpips", "dreamsim", "met3r"):
            m = getattr(self, name)
            if isinstance(m, Unavailable):
                out[name] = m.reason
        if isinstance(self.inception, Unavailable):
            for name in ("fid", "kid", "incep_pool", "incep_mixed"):
                out[name] = self.inception.reason
        if isinstance(self.lpips, LPIPSMetric) and self.lpips.random_backbone:
            out["lpips_note"] = "LPIPS computed with a RANDOM AlexNet backbone (pipeline test, not LPIPS)"
        return out

    def per_frame(self, pred: torch.Tensor, gt: torch.Tensor) -> dict[str, np.ndarray]:
        out = {"psnr": psnr(pred, gt).numpy(), "ssim": ssim(pred, gt).numpy()}
        if not isinstance(self.lpips, Unavailable):
            out["lpips"] = self.lpips(pred, gt).numpy()
        if not isinstance(self.dreamsim, Unavailable):
            out["dreamsim"] = self.dreamsim(pred, gt).numpy()
        return out

    def features(self, images: torch.Tensor, key=None) -> dict | None:
        """Inception pool3 features + the Mixed_6e map (`InceptionFeatures.extract`), cached by key."""
        if isinstance(self.inception, Unavailable):
            return None
        if key is not None and key in self._gt_feats:
            return self._gt_feats[key]
        f = self.inception.extract(images)
        if key is not None:
            self._gt_feats[key] = f
        return f

    def inception_paired(self, pred: torch.Tensor, gt: torch.Tensor, gt_key=None) -> tuple[dict, dict | None]:
        """-> (paired per frame {"incep_pool": (B,), "incep_mixed": (B,)}, the pool3 features
        {"pred": (B, 2048), "gt": (B, 2048)} the set metrics take); ({}, None) when the Inception is
        unavailable. Per frame: a frame's values do not depend on the others in the batch."""
        fg = self.features(gt, gt_key)
        if fg is None:
            return {}, None
        fp = self.inception.extract(pred)
        paired = {"incep_pool": feature_distance(fp["pool"], fg["pool"])}
        if "mixed_7" in fp and "mixed_7" in fg:
            paired["incep_mixed"] = map_distance(fp["mixed_7"], fg["mixed_7"])
        return paired, {"pred": fp["pool"], "gt": fg["pool"]}

    @staticmethod
    def set_metrics(pred_pool: np.ndarray, gt_pool: np.ndarray) -> dict:
        """FID and KID of two sets of pool3 features (N, 2048), N >= 2: {"fid", "kid",
        "kid_subset_std", "kid_subset_size"}; {} for fewer than 2 samples. Over the WHOLE set: under
        torchrun rank 0 computes them on every rank's gathered features."""
        if pred_pool.shape[0] < 2:
            return {}
        k = kernel_inception_distance(pred_pool, gt_pool)
        return {"fid": frechet_distance(pred_pool, gt_pool), "kid": k["kid"], "kid_subset_std": k["kid_subset_std"],
                "kid_subset_size": k["subset_size"]}


def _met3r_reason() -> str:
    if importlib.util.find_spec("met3r") is None:
        return ("MEt3R needs the `met3r` package and DUSt3R weights (pip install met3r per its README, "
                "weights from a local folder); not installed here")
    return "MEt3R package found but no local DUSt3R weights adapter is configured in this build"
