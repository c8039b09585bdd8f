"""Bidirectional epipolar masks: construction, reliability gating, temporal smoothing, cache.

`drnwm.models.attention_masks` turns the L x L masks into SDPA masks.
"""

from drnwm.masks.cache import MaskCache, build_cache
from drnwm.masks.epipolar import (
    MaskConfig,
    MaskResult,
    TripletMasks,
    build_triplet_masks,
    full_masks,
    masks_from_correspondences,
    reliability,
    smooth_chunk_masks,
)

__all__ = [
    "MaskConfig", "MaskResult", "TripletMasks", "build_triplet_masks", "full_masks",
    "masks_from_correspondences", "reliability", "smooth_chunk_masks", "MaskCache", "build_cache",
]
