"""Kept for old imports: the perceptual metrics live in `drnwm.metrics.perceptual`, below both
evaluation and planning (planning's LPIPS cost uses them without importing eval)."""

from drnwm.metrics.perceptual import *  # noqa: F401,F403
from drnwm.metrics.perceptual import (FID_INCEPTION_ENV, FID_INCEPTION_SHA256, FID_INCEPTION_TRUST_ENV,  # noqa: F401
                                      FID_MIN_SAMPLES, LPIPS_BACKBONE_ENV, PSNR_CAP_DB)
