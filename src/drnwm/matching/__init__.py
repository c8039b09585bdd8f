"""Feature matching between two images: one `Matcher` interface, SIFT (weight-free default), KLT
(corner tracking, for small images), dense DIS flow (detector-free; measured, not chosen) and LoFTR
(the paper's matcher, local weights), match filters (confidence, dark borders, sky, semantic hook),
and `build_matcher` (spec -> matcher)."""

from drnwm.matching.base import Matcher, to_uint8_image
from drnwm.matching.build import build_matcher
from drnwm.matching.dense import DenseFlowMatcher
from drnwm.matching.filters import BorderFilter, ConfidenceFilter, SemanticFilter, SkyFilter
from drnwm.matching.klt import KLTMatcher
from drnwm.matching.loftr import LoFTRMatcher
from drnwm.matching.sift import SiftMatcher

__all__ = [
    "Matcher", "build_matcher", "to_uint8_image", "SiftMatcher", "KLTMatcher", "DenseFlowMatcher", "LoFTRMatcher",
    "ConfidenceFilter", "BorderFilter", "SkyFilter", "SemanticFilter",
]
