"""`build_matcher(spec)`: a matcher from its plain-data spec (cache keys, worker processes, configs).

Apart from `base.py` so that the matchers import the interface and this module imports the
matchers, with no import circle.
"""

from __future__ import annotations

from drnwm.matching.base import Matcher
from drnwm.matching.dense import DenseFlowMatcher
from drnwm.matching.filters import BorderFilter, SkyFilter
from drnwm.matching.klt import KLTMatcher
from drnwm.matching.loftr import LoFTRMatcher
from drnwm.matching.sift import SiftMatcher

MATCHERS = {"sift": SiftMatcher, "loftr": LoFTRMatcher, "klt": KLTMatcher, "dense": DenseFlowMatcher}


def build_matcher(spec: dict | str) -> Matcher:
    """{"name": "sift", ...kwargs}, {"name": "klt", ...} or {"name": "loftr", "weights_path": ...} -> Matcher.

    Default filters: dark-border rejection for all; LoFTR also keeps confidence >= its threshold.
    """
    spec = {"name": spec} if isinstance(spec, str) else dict(spec)
    name = spec.pop("name")
    sky = spec.pop("sky_filter", False)
    filters: list = [BorderFilter()]
    if sky:
        filters.append(SkyFilter())
    if name not in MATCHERS:
        raise ValueError(f"unknown matcher {name!r} ({', '.join(MATCHERS)})")
    return MATCHERS[name](filters=filters, **spec)
