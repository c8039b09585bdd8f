"""Evaluation: perceptual / geometric / planning metrics per horizon, runs, paper-style reports.

    from drnwm.eval import psnr, ssim, LPIPSMetric, InceptionFeatures, frechet_distance
    from drnwm.eval.config import EvalConfig                # `drnwm eval`
    from drnwm.eval.runner import run_eval
    from drnwm.eval.report import build_report               # `drnwm eval compare`
    from drnwm.eval.tables import horizon_table, Table        # the paper's tables
    from drnwm.eval.figures import plot_metric, plot_strip    # metric-vs-horizon plots, strips
    from drnwm.metrics.stats import paired_difference, win_rate  # paired bootstrap CI over cases
    from drnwm.eval.flow import flow_error                   # dense flow EPE (synthetic world)
ED / SE per pair live in `drnwm.eval.geometric` (geometry module); the synthetic world's
ground-truth reprojection error in `drnwm.eval.drift`.
"""

from drnwm.metrics.perceptual import (DreamSimMetric, InceptionFeatures, LPIPSMetric, Unavailable, feature_distance,
                                   frechet_distance, kernel_inception_distance, map_distance, psnr, ssim, try_build)
from drnwm.metrics.stats import paired_difference, win_rate

__all__ = ["psnr", "ssim", "LPIPSMetric", "DreamSimMetric", "InceptionFeatures", "frechet_distance",
           "kernel_inception_distance", "feature_distance", "map_distance", "paired_difference", "win_rate",
           "Unavailable", "try_build"]
