"""KLT (Shi-Tomasi corners tracked by pyramidal Lucas-Kanade, OpenCV) with a forward-backward check.

Ours, not the paper's (the paper matches with LoFTR). At 64 px SIFT finds a median of 6-7
past-future matches; corners tracked by LK on the frames enlarged 4 x give about 3 x as many
pose-consistent ones as SIFT at 4 x, a little less accurate against the exact correspondences
(docs/masks.md, "Small images"). Weight-free and deterministic. Frames a few steps apart on a
driving robot are a small-baseline pair, the case LK is made for.
"""

from __future__ import annotations

import cv2
import numpy as np

from drnwm.matching.base import Matcher, no_matches, upscaled_gray


class KLTMatcher(Matcher):
    """Corners of image a (`cv2.goodFeaturesToTrack`) tracked into image b and back.

    upscale: both images are enlarged this much (bicubic) before detection and tracking, keypoints
    are mapped back to the original pixel grid (pixel centres at integers); max_corners, quality,
    min_distance (original pixels): the Shi-Tomasi detector; win, levels: the LK window and pyramid;
    a track is kept when both directions converge and the backward track returns within
    `fb_threshold` original pixels of its start. confidence = 1 - fb_error / fb_threshold, in (0, 1].
    """

    name = "klt"

    def __init__(self, upscale: float = 4.0, max_corners: int = 1000, quality: float = 0.005,
                 min_distance: float = 2.0, win: int = 21, levels: int = 4, fb_threshold: float = 0.5, filters=()):
        super().__init__(filters)
        if not upscale >= 1:
            raise ValueError(f"KLTMatcher upscale must be >= 1, got {upscale}")
        if not fb_threshold > 0:
            raise ValueError(f"KLTMatcher fb_threshold must be > 0, got {fb_threshold}")
        self.upscale, self.max_corners, self.quality = float(upscale), int(max_corners), float(quality)
        self.min_distance, self.win, self.levels = float(min_distance), int(win), int(levels)
        self.fb_threshold = float(fb_threshold)

    def spec(self) -> dict:
        return {"name": self.name, "upscale": self.upscale, "max_corners": self.max_corners, "quality": self.quality,
                "min_distance": self.min_distance, "win": self.win, "levels": self.levels,
                "fb_threshold": self.fb_threshold}

    def _match_raw(self, img_a, img_b):
        s = self.upscale
        ga, gb = upscaled_gray(img_a, s), upscaled_gray(img_b, s)
        p0 = cv2.goodFeaturesToTrack(ga, self.max_corners, self.quality, self.min_distance * s)
        if p0 is None or len(p0) == 0:
            return no_matches()
        lk = dict(winSize=(self.win, self.win), maxLevel=self.levels,
                  criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
        p1, st, _ = cv2.calcOpticalFlowPyrLK(ga, gb, p0, None, **lk)
        back, st_b, _ = cv2.calcOpticalFlowPyrLK(gb, ga, p1, None, **lk)
        fb = np.linalg.norm(back - p0, axis=-1)[:, 0] / s
        ok = (st[:, 0] == 1) & (st_b[:, 0] == 1) & (fb < self.fb_threshold)
        if not ok.any():
            return no_matches()
        # pixel centres: x_orig + 0.5 = (x_up + 0.5) / s
        ka = (p0[ok, 0] + 0.5) / s - 0.5
        kb = (p1[ok, 0] + 0.5) / s - 0.5
        return ka, kb, (1.0 - fb[ok] / self.fb_threshold).astype(np.float32)
