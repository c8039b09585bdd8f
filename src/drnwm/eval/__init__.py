"""Evaluation: perceptual / geometric / planning metrics per horizon, runs, paper-style reports.

    from drnwm.eval import psnr, ssim, LPIPSMetric, InceptionFeatures, frechet_distance
    from drnwm.eval.runner import EvalConfig, run_eval       # `drnwm eval`
    from drnwm.eval.report import build_report               # `drnwm eval compare`
ED / SE per pair live in `drnwm.eval.geometric` (geometry module); the synthetic world's
ground-truth reprojection error in `drnwm.eval.drift`.
"""

from drnwm.eval.perceptual import (DreamSimMetric, InceptionFeatures, LPIPSMetric, Unavailable, frechet_distance,
                                   psnr, ssim, try_build)

__all__ = ["psnr", "ssim", "LPIPSMetric", "DreamSimMetric", "InceptionFeatures", "frechet_distance", "Unavailable",
           "try_build"]
