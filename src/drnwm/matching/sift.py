"""SIFT (OpenCV) + Lowe's ratio test: the weight-free default matcher."""

from __future__ import annotations

import hashlib
from collections import OrderedDict

import cv2
import numpy as np

from drnwm.matching.base import Matcher


class SiftMatcher(Matcher):
    """SIFT keypoints, brute-force L2 kNN (k = 2), Lowe ratio test, optional mutual check.

    confidence = 1 - d1 / d2 (d1, d2: distances to the best and second-best descriptor), in [0, 1];
    the ratio test keeps d1 / d2 < `ratio`, so kept matches have confidence > 1 - ratio.
    Detections of the last `cache_size` images (keyed by a hash of their pixels) are reused: a
    triplet matches each frame against two others, and a chunk's goals share p and f.

    `upscale` > 1 detects on the image enlarged by that factor (bicubic) and maps the keypoints back
    to the original pixel grid. Small images need it: on 64 px synthetic-world frames SIFT finds a
    median of 7 past-future matches at 1x and 30 at 4x, and the share of triplets whose masks pass
    the reliability gate goes from 0% to 20-25% (docs/masks.md).
    """

    name = "sift"

    def __init__(self, ratio: float = 0.8, max_features: int = 2000, mutual: bool = True,
                 contrast_threshold: float = 0.02, cache_size: int = 8, filters=(), upscale: float = 1.0):
        super().__init__(filters)
        if not upscale >= 1:
            raise ValueError(f"SiftMatcher upscale must be >= 1, got {upscale}")
        self.upscale = float(upscale)
        self.cache_size = cache_size
        self._features: OrderedDict = OrderedDict()
        self.ratio, self.max_features, self.mutual = ratio, max_features, mutual
        self.contrast_threshold = contrast_threshold

    def spec(self) -> dict:
        spec = {"name": self.name, "ratio": self.ratio, "max_features": self.max_features,
                "mutual": self.mutual, "contrast_threshold": self.contrast_threshold}
        if self.upscale != 1:  # only when used, so existing mask-cache keys stay valid
            spec["upscale"] = self.upscale
        return spec

    def _detect(self, img: np.ndarray):
        key = hashlib.blake2b(img.tobytes(), digest_size=16, key=str(img.shape).encode()).digest()
        if key in self._features:
            self._features.move_to_end(key)
            return self._features[key]
        out = self._detect_uncached(img)
        if self.cache_size > 0:
            self._features[key] = out
            while len(self._features) > self.cache_size:
                self._features.popitem(last=False)
        return out

    def _detect_uncached(self, img: np.ndarray):
        sift = cv2.SIFT_create(nfeatures=self.max_features, contrastThreshold=self.contrast_threshold)
        gray = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
        s = self.upscale
        if s != 1:
            gray = cv2.resize(gray, None, fx=s, fy=s, interpolation=cv2.INTER_CUBIC)
        kps, desc = sift.detectAndCompute(gray, None)
        pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
        if s != 1:  # pixel centres: x_orig + 0.5 = (x_up + 0.5) / s
            pts = (pts + 0.5) / s - 0.5
        return pts, desc

    def _match_raw(self, img_a, img_b):
        empty = (np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32), np.zeros(0, np.float32))
        pa, da = self._detect(img_a)
        pb, db = self._detect(img_b)
        if da is None or db is None or len(da) < 2 or len(db) < 2:
            return empty
        bf = cv2.BFMatcher(cv2.NORM_L2)
        knn = bf.knnMatch(da, db, k=2)
        ia, ib, conf = [], [], []
        for pair in knn:
            if len(pair) < 2:
                continue
            m, n = pair
            r = m.distance / max(n.distance, 1e-12)
            if r < self.ratio:
                ia.append(m.queryIdx), ib.append(m.trainIdx), conf.append(1.0 - r)
        if not ia:
            return empty
        ia, ib, conf = np.array(ia), np.array(ib), np.array(conf, np.float32)
        if self.mutual:
            back = {m.queryIdx: m.trainIdx for m in bf.match(db, da)}
            keep = np.array([back.get(j, -1) == i for i, j in zip(ia, ib)], bool)
            ia, ib, conf = ia[keep], ib[keep], conf[keep]
        return pa[ia], pb[ib], conf
