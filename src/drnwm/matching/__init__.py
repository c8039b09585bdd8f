"""Feature matching between two images: one `Matcher` interface, SIFT (weight-free default) and
LoFTR (the paper's matcher, local weights), and match filters (confidence, dark borders, sky,
semantic hook)."""

from drnwm.matching.base import Matcher, build_matcher, to_uint8_image
from drnwm.matching.filters import BorderFilter, ConfidenceFilter, SemanticFilter, SkyFilter
from drnwm.matching.loftr import LoFTRMatcher
from drnwm.matching.sift import SiftMatcher

__all__ = [
    "Matcher", "build_matcher", "to_uint8_image", "SiftMatcher", "LoFTRMatcher",
    "ConfidenceFilter", "BorderFilter", "SkyFilter", "SemanticFilter",
]
