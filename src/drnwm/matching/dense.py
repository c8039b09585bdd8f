"""Dense, detector-free matching: DIS optical flow (OpenCV) both ways, sampled on a regular grid,
kept where the two flows agree (forward-backward check).

Ours, not the paper's, but in the role of its LoFTR: LoFTR is detector-free and matches on a coarse
grid (1/8 of its input) with a confidence per cell; this matcher matches on a grid of the same
density (`stride` original pixels: 2 px at 64 px enlarged 4x = 1/8 of the 256 px it works on) and
its confidence is the forward-backward agreement. Points on flat image areas, where any flow agrees
with itself, are dropped by a minimum-texture test (`min_texture`, the smaller eigenvalue of the
local structure tensor, as Shi-Tomasi's corner measure but with a low bar). Weight-free; the same
input gives the same matches (tested).

Tried because KLT loses about three quarters of its tracks on generated frames (65 -> 15-20
past-future matches) and the reliability gate closes. Measured (docs/masks.md, "Are the matches on
generated frames right?"): as accurate as KLT on true frames with more matches, but fewer ungated
triplets (its flow fails on fast turns where KLT's pyramid still tracks corners) and worse on
generated frames. A measured option (`masks.matcher: dense`), not the chosen matcher.
"""

from __future__ import annotations

import cv2
import numpy as np

from drnwm.matching.base import Matcher, no_matches, upscaled_gray

_PRESETS = {"ultrafast": cv2.DISOPTICAL_FLOW_PRESET_ULTRAFAST, "fast": cv2.DISOPTICAL_FLOW_PRESET_FAST,
            "medium": cv2.DISOPTICAL_FLOW_PRESET_MEDIUM}


class DenseFlowMatcher(Matcher):
    """DIS flow a -> b and b -> a on the images enlarged `upscale` times, sampled every `stride`
    original pixels (cell centres); a point is kept when p + flow_ab(p) lies inside b, the backward
    flow brings it back within `fb_threshold` original pixels, and the structure-tensor minimum
    eigenvalue at p (3 x 3 window, on the enlarged grey image in [0, 1]) is at least `min_texture`.
    confidence = 1 - fb_error / fb_threshold, in (0, 1].
    """

    name = "dense"

    def __init__(self, upscale: float = 4.0, stride: float = 2.0, fb_threshold: float = 0.5,
                 min_texture: float = 1e-4, preset: str = "medium", filters=()):
        super().__init__(filters)
        if not upscale >= 1:
            raise ValueError(f"DenseFlowMatcher upscale must be >= 1, got {upscale}")
        if not stride > 0 or not fb_threshold > 0 or not min_texture >= 0:
            raise ValueError(f"DenseFlowMatcher needs stride > 0, fb_threshold > 0, min_texture >= 0, got "
                             f"{stride}, {fb_threshold}, {min_texture}")
        if preset not in _PRESETS:
            raise ValueError(f"DenseFlowMatcher preset must be one of {', '.join(_PRESETS)}, got {preset!r}")
        self.upscale, self.stride, self.fb_threshold = float(upscale), float(stride), float(fb_threshold)
        self.min_texture, self.preset = float(min_texture), preset

    def spec(self) -> dict:
        return {"name": self.name, "upscale": self.upscale, "stride": self.stride, "fb_threshold": self.fb_threshold,
                "min_texture": self.min_texture, "preset": self.preset}

    def _match_raw(self, img_a, img_b):
        s = self.upscale
        ga, gb = upscaled_gray(img_a, s), upscaled_gray(img_b, s)
        Hs, Ws = ga.shape
        dis = cv2.DISOpticalFlow_create(_PRESETS[self.preset])
        fwd = dis.calc(ga, gb, None)
        bwd = dis.calc(gb, ga, None)
        # grid of cell centres in original pixels (pixel centres at integers), then enlarged coordinates
        H, W = img_a.shape[:2]
        st = self.stride
        ys = np.arange(st / 2 - 0.5, H - 0.5, st)
        xs = np.arange(st / 2 - 0.5, W - 0.5, st)
        gx, gy = np.meshgrid(xs, ys)
        pa = np.stack([gx.ravel(), gy.ravel()], -1).astype(np.float32)
        pa_up = (pa + 0.5) * s - 0.5
        ui = np.clip(np.round(pa_up[:, 0]).astype(int), 0, Ws - 1)
        vi = np.clip(np.round(pa_up[:, 1]).astype(int), 0, Hs - 1)
        pb_up = pa_up + fwd[vi, ui]
        inside = (pb_up[:, 0] >= 0) & (pb_up[:, 0] <= Ws - 1) & (pb_up[:, 1] >= 0) & (pb_up[:, 1] <= Hs - 1)
        if not inside.any():
            return no_matches()
        back = cv2.remap(bwd, pb_up[:, 0].reshape(1, -1), pb_up[:, 1].reshape(1, -1), cv2.INTER_LINEAR,
                         borderMode=cv2.BORDER_REPLICATE)[0]
        fb = np.linalg.norm(pb_up + back - pa_up, axis=-1) / s
        texture = cv2.cornerMinEigenVal(ga.astype(np.float32) / 255.0, 3)[vi, ui]
        ok = inside & (fb < self.fb_threshold) & (texture >= self.min_texture)
        if not ok.any():
            return no_matches()
        ka = pa[ok]
        kb = (pb_up[ok] + 0.5) / s - 0.5
        return ka, kb, (1.0 - fb[ok] / self.fb_threshold).astype(np.float32)
