"""Bidirectional epipolar masks (paper: "Bidirectional Epipolar Masking" and its appendix).

For a triplet (past p, goal g, future f) and a correspondence x_p <-> x_f, the goal location is the
intersection z = (F_p->g x_p) x (F_f->g x_f). M_past, M_fut in {0,1}^{L x L}: rows = source tokens
(p or f), columns = goal tokens; the p-token of x_p and the f-token of x_f are connected only to
the goal token containing z. Rows without a valid correspondence stay all True (full attention).
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field

import numpy as np
import torch

from drnwm.errors import ConfigFieldError
from drnwm.geometry.epipolar import (
    epipolar_distance,
    epipolar_lines,
    estimate_fundamental,
    fundamental_from_se2,
    fundamental_is_degenerate,
    homography_inlier_ratio,
    intersect_lines,
    lines_through_cells,
    pixel_to_token,
)
from drnwm.matching import SiftMatcher
from drnwm.utils.config import strict_from_dict


MASK_MATCHERS = ("sift", "klt", "dense")
_KEY_OPTIONAL = ("matcher", "match_upscale")
# A field that was validated but never used (the matchers' own ratio tests decide), removed; its old
# default stays in the hash and is dropped from old dicts, so caches built before keep their key.
_REMOVED_FIELDS = {"tau_match": 0.8}


@dataclass(frozen=True)
class MaskConfig:
    """The paper's defaults (appendix "Hyperparameters"); min_angle_deg is ours (the paper only says
    "numerically unstable" intersections are discarded)."""

    image_size: tuple[int, int] = (224, 224)
    grid: tuple[int, int] = (14, 14)
    ransac_threshold: float = 3.0
    min_matches: int = 8
    ransac_method: str = "ransac"
    ransac_confidence: float = 0.999
    n_min: int = 16
    n_sat: int = 64
    tau_rel: float = 0.1
    alpha: float = 0.6
    tau_temp: float = 0.5
    variant: str = "point"
    min_angle_deg: float = 5.0
    # Ours (not in the paper): a RANSAC F whose inliers a homography explains this well (share of
    # F inliers also H inliers >= max_homography_ratio) is a pure rotation or a planar view, with
    # no usable epipolar geometry -> that pair's r = 0. None turns the test off. 0.94 from the
    # measured ratios in docs/masks.md (pure rotations 0.95-1.00; real baselines mostly <= 0.93).
    max_homography_ratio: float | None = 0.94
    seed: int = 0
    # Ours: the matcher the mask builders (`drnwm.masks.chunk`) use for the correspondences, and the
    # factor its images are enlarged by. "sift" at 1 x is the default; at 64 px it finds too few
    # matches and every triplet is gated off, "klt" at 4 x is the measured small-image setting
    # (docs/masks.md, "Small images"); "dense" (DIS flow, detector-free) was measured and not chosen.
    # A mask cache records its own matcher spec instead.
    matcher: str = "sift"
    match_upscale: float = 1.0

    def __post_init__(self):
        # (field, ok, detail): the error names the field ("MaskConfig.alpha ..."); the training config
        # re-labels it with its key ("masks.alpha ..."), so these are the one copy of the mask-value checks.
        checks = (
            ("variant", self.variant in ("point", "line"), f"must be 'point' or 'line', got {self.variant!r}"),
            ("n_min / n_sat", 0 <= self.n_min < self.n_sat, f"need 0 <= n_min < n_sat, got {self.n_min}, {self.n_sat}"),
            ("tau_rel", 0 <= self.tau_rel <= 1, f"must be in [0, 1], got {self.tau_rel}"),
            ("alpha", 0 <= self.alpha < 1, f"must be in [0, 1), got {self.alpha}"),
            ("tau_temp", 0 < self.tau_temp < 1, f"must be in (0, 1), got {self.tau_temp}"),
            ("max_homography_ratio", self.max_homography_ratio is None or 0 < self.max_homography_ratio <= 1,
             f"must be in (0, 1] or None, got {self.max_homography_ratio}"),
            ("matcher", self.matcher in MASK_MATCHERS, f"must be one of {', '.join(MASK_MATCHERS)}, got {self.matcher!r}"),
            ("match_upscale", not isinstance(self.match_upscale, bool) and isinstance(self.match_upscale, (int, float))
             and 1 <= self.match_upscale <= 16, f"must be a number in [1, 16], got {self.match_upscale!r}"),
        )
        for field_name, ok, detail in checks:
            if not ok:
                raise ConfigFieldError("MaskConfig", field_name, detail)
        object.__setattr__(self, "image_size", tuple(int(v) for v in self.image_size))
        object.__setattr__(self, "grid", tuple(int(v) for v in self.grid))

    @property
    def num_tokens(self) -> int:
        return self.grid[0] * self.grid[1]

    def to_dict(self) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(self).items()}

    @classmethod
    def from_dict(cls, d: dict) -> "MaskConfig":
        d = {k: v for k, v in d.items() if k not in _REMOVED_FIELDS}
        return strict_from_dict(cls, d, "MaskConfig")

    def key(self, **extra) -> str:
        """Short hash of these settings plus anything else that produced a mask (source, matcher)."""
        cfg = {**self.to_dict(), **_REMOVED_FIELDS}
        for name in _KEY_OPTIONAL:  # fields added later: absent at their default, so old keys stay valid
            if cfg[name] == type(self).__dataclass_fields__[name].default:
                del cfg[name]
        blob = json.dumps({"cfg": cfg, **extra}, sort_keys=True, default=str)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


@dataclass
class MaskResult:
    """M_past, M_fut (L, L) bool; goal_points (N, 2) (zeros where invalid); valid (N,) bool."""

    M_past: torch.Tensor
    M_fut: torch.Tensor
    goal_points: torch.Tensor
    valid: torch.Tensor

    @property
    def n_valid(self) -> int:
        return int(self.valid.sum())


def full_masks(num_tokens: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Masks off: every source row attends to every goal token."""
    return torch.ones(num_tokens, num_tokens, dtype=torch.bool), torch.ones(num_tokens, num_tokens, dtype=torch.bool)


def _rows_from_pairs(src_tokens: torch.Tensor, goal_sets: torch.Tensor, L: int) -> torch.Tensor:
    """src_tokens (N,), goal_sets (N, L) bool -> (L, L) mask; rows without a pair stay all True."""
    counts = torch.zeros(L, L, dtype=torch.float32)
    if len(src_tokens):
        counts.index_add_(0, src_tokens, goal_sets.to(torch.float32))
    M = counts > 0
    touched = torch.zeros(L, dtype=torch.bool)
    touched[src_tokens] = True
    M[~touched] = True
    # A touched row whose goal sets were all empty (cannot happen for valid pairs) must not be all False.
    M[~M.any(1)] = True
    return M


def masks_from_correspondences(
    pts_past: torch.Tensor,
    pts_fut: torch.Tensor,
    F_past_goal: torch.Tensor | None,
    F_fut_goal: torch.Tensor | None,
    image_size: tuple[int, int] = (224, 224),
    grid: tuple[int, int] = (14, 14),
    variant: str = "point",
    min_angle_deg: float = 5.0,
) -> MaskResult:
    """Masks from matched points x_p <-> x_f and the fundamental matrices into the goal frame.

    pts_past (N, 2), pts_fut (N, 2) pixels; F_past_goal, F_fut_goal (3, 3) with x_g^T F x_src = 0;
    image_size (H, W) of all three frames; grid (gh, gw) -> MaskResult with L = gh * gw.
    variant "point": the p-token and f-token of each valid correspondence enable only the goal token
    containing the intersection z (valid: see `intersect_lines`). variant "line" (one-sided, for the
    ablation without a future anchor): a source token enables every goal token its own epipolar line
    crosses; M_fut uses F_fut_goal when given (else stays all True); goal_points are zeros.
    A missing or zero F gives no valid correspondence (all True rows).
    """
    L = grid[0] * grid[1]
    pts_past = torch.as_tensor(pts_past, dtype=torch.float64).reshape(-1, 2)
    pts_fut = torch.as_tensor(pts_fut, dtype=torch.float64).reshape(-1, 2)
    N = len(pts_past)
    tok_p = pixel_to_token(pts_past, image_size, grid)
    tok_f = pixel_to_token(pts_fut, image_size, grid)
    zeros = torch.zeros(N, 2, dtype=torch.float64)
    none = torch.zeros(N, dtype=torch.bool)
    if variant == "line":
        M = []
        valids = []
        for F, pts, tok in ((F_past_goal, pts_past, tok_p), (F_fut_goal, pts_fut, tok_f)):
            if N == 0 or fundamental_is_degenerate(F):
                M.append(torch.ones(L, L, dtype=torch.bool))
                valids.append(none)
                continue
            cells = lines_through_cells(epipolar_lines(F.to(torch.float64), pts), image_size, grid)
            ok = cells.any(1)
            M.append(_rows_from_pairs(tok[ok], cells[ok], L))
            valids.append(ok)
        valid = valids[0] if fundamental_is_degenerate(F_fut_goal) else valids[0] & valids[1]
        return MaskResult(M[0], M[1], zeros, valid)
    if variant != "point":
        raise ValueError(f"variant must be 'point' or 'line', got {variant!r}")
    if N == 0 or fundamental_is_degenerate(F_past_goal) or fundamental_is_degenerate(F_fut_goal):
        Mp, Mf = full_masks(L)
        return MaskResult(Mp, Mf, zeros, none)
    l_p = epipolar_lines(F_past_goal.to(torch.float64), pts_past)
    l_f = epipolar_lines(F_fut_goal.to(torch.float64), pts_fut)
    z, valid = intersect_lines(l_p, l_f, image_size, min_angle_deg=min_angle_deg)
    tok_g = pixel_to_token(z, image_size, grid)
    onehot = torch.nn.functional.one_hot(tok_g[valid], L).to(torch.bool)
    M_past = _rows_from_pairs(tok_p[valid], onehot, L)
    M_fut = _rows_from_pairs(tok_f[valid], onehot, L)
    return MaskResult(M_past, M_fut, z, valid)


def reliability(n_inliers: int, F_exists: bool, n_min: int = 16, n_sat: int = 64) -> float:
    """r = 1[F exists] * clip((n - n_min) / (n_sat - n_min), 0, 1) (paper, reliability-aware gating)."""
    if not F_exists:
        return 0.0
    return float(np.clip((n_inliers - n_min) / (n_sat - n_min), 0.0, 1.0))


@dataclass
class TripletMasks:
    """Masks of one (past, goal, future) triplet.

    M_past, M_fut (L, L) bool (all True when `gated`); reliability = r_triplet; pair_reliability:
    {"p->g", "p->f", "f->g"} (matches) or {"p->f"} (poses); result: the ungated MaskResult;
    pts_past, pts_fut: the correspondences used; F: the fundamental matrices into the goal;
    homography_ratio: per pair, the share of F inliers a homography explains (matches only).
    """

    M_past: torch.Tensor
    M_fut: torch.Tensor
    reliability: float
    gated: bool
    pair_reliability: dict = field(default_factory=dict)
    result: MaskResult | None = None
    pts_past: torch.Tensor | None = None
    pts_fut: torch.Tensor | None = None
    F_past_goal: torch.Tensor | None = None
    F_fut_goal: torch.Tensor | None = None
    homography_ratio: dict = field(default_factory=dict)


def _image_size(img) -> tuple[int, int]:
    a = img.shape
    return (int(a[-2]), int(a[-1])) if (len(a) == 3 and a[0] == 3 and a[-1] != 3) else (int(a[0]), int(a[1]))


def _fit_pair(ka, kb, cfg: MaskConfig):
    """RANSAC F for one matched pair -> (F, inliers, r, homography ratio). r = 0 when a homography
    explains (nearly) all of F's inliers: rotation-only or planar view, F is arbitrary."""
    F, inl = estimate_fundamental(ka, kb, threshold=cfg.ransac_threshold, min_matches=cfg.min_matches,
                                  method=cfg.ransac_method, confidence=cfg.ransac_confidence, seed=cfg.seed)
    r = reliability(int(inl.sum()), F is not None, cfg.n_min, cfg.n_sat)
    ratio = 0.0
    if F is not None and cfg.max_homography_ratio is not None:
        ratio = homography_inlier_ratio(ka, kb, inl, threshold=cfg.ransac_threshold,
                                        confidence=cfg.ransac_confidence, seed=cfg.seed)
        if ratio >= cfg.max_homography_ratio:
            r = 0.0
    return F, inl, r, ratio


def _pair_geometry(matcher, a, b, cfg: MaskConfig):
    ka, kb, _ = matcher.match(a, b)
    F, inl, r, ratio = _fit_pair(ka, kb, cfg)
    return ka, kb, F, inl, r, ratio


def build_triplet_masks(
    img_p,
    img_g=None,
    img_f=None,
    source: str = "matches",
    matcher=None,
    camera=None,
    pose_p: torch.Tensor | None = None,
    pose_g: torch.Tensor | None = None,
    pose_f: torch.Tensor | None = None,
    cfg: MaskConfig | None = None,
    pf_matches: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> TripletMasks:
    """Masks for one triplet from images (uint8 (H, W, 3) or float (3, H, W) in [-1, 1]).

    source "matches" (the paper's training path): match p-g, p-f, f-g; RANSAC F for each pair;
    r_triplet = min of the three reliabilities (a pair whose F inliers a homography explains, share
    >= cfg.max_homography_ratio, has r = 0: pure rotation or planar view); the correspondences are the RANSAC inliers of p-f,
    and the lines use F_p->g, F_f->g. source "poses": F_p->g and F_f->g from the SE(2) poses and the
    camera (img_g is not needed, as at inference); correspondences from matching p-f, kept when
    within `ransac_threshold` px of the pose-derived epipolar line F_p->f; r = reliability of that
    count (F exists unless the motion is a pure rotation). `pf_matches` = precomputed (x_p, x_f)
    matches for p-f (shared across the goals of a chunk). r_triplet < tau_rel -> masks all True and
    `gated` True.
    """
    cfg = cfg or MaskConfig()
    if matcher is None:
        matcher = SiftMatcher()
    image_size = _image_size(img_p)
    L = cfg.grid[0] * cfg.grid[1]
    if source == "matches":
        if img_g is None or img_f is None:
            raise ValueError("source='matches' needs the past, goal and future images")
        _, _, F_pg, _, r_pg, h_pg = _pair_geometry(matcher, img_p, img_g, cfg)
        _, _, F_fg, _, r_fg, h_fg = _pair_geometry(matcher, img_f, img_g, cfg)
        if pf_matches is None:
            pf_matches = matcher.match(img_p, img_f)[:2]
        kp, kf = pf_matches
        F_pf, inl, r_pf, h_pf = _fit_pair(kp, kf, cfg)
        pairs = {"p->g": r_pg, "p->f": r_pf, "f->g": r_fg}
        h_ratio = {"p->g": h_pg, "p->f": h_pf, "f->g": h_fg}
    elif source == "poses":
        if camera is None or pose_p is None or pose_g is None or pose_f is None:
            raise ValueError("source='poses' needs camera, pose_p, pose_g and pose_f")
        pose_p, pose_g, pose_f = (torch.as_tensor(p, dtype=torch.float64) for p in (pose_p, pose_g, pose_f))
        F_pg = fundamental_from_se2(pose_p, pose_g, camera)
        F_fg = fundamental_from_se2(pose_f, pose_g, camera)
        F_pf = fundamental_from_se2(pose_p, pose_f, camera)
        if pf_matches is None:
            pf_matches = matcher.match(img_p, img_f)[:2]
        kp, kf = pf_matches
        if fundamental_is_degenerate(F_pf) or len(kp) == 0:
            inl = torch.zeros(len(kp), dtype=torch.bool)
        else:
            inl = epipolar_distance(F_pf, kp.double(), kf.double()) <= cfg.ransac_threshold
        F_ok = not (fundamental_is_degenerate(F_pf) or fundamental_is_degenerate(F_pg)
                    or fundamental_is_degenerate(F_fg))
        pairs = {"p->f": reliability(int(inl.sum()), F_ok, cfg.n_min, cfg.n_sat)}
        h_ratio = {}
    else:
        raise ValueError(f"source must be 'matches' or 'poses', got {source!r}")

    r = min(pairs.values())
    pts_p, pts_f = kp[inl], kf[inl]
    result = masks_from_correspondences(pts_p, pts_f, F_pg, F_fg, image_size, cfg.grid, cfg.variant,
                                        cfg.min_angle_deg)
    gated = r < cfg.tau_rel
    if gated:
        M_past, M_fut = full_masks(L)
    else:
        M_past, M_fut = result.M_past, result.M_fut
    return TripletMasks(M_past, M_fut, r, gated, pairs, result, pts_p, pts_f, F_pg, F_fg, h_ratio)


def smooth_chunk_masks(masks: torch.Tensor, alpha: float = 0.6, tau_temp: float = 0.5) -> torch.Tensor:
    """EMA over the K frames of a chunk, then threshold (paper: alpha 0.6, tau_temp 0.5).

    masks (K, L, L) or (B, K, L, L) bool -> same shape bool. M_bar_0 = M_0 (the paper leaves the
    start open), M_bar_t = alpha M_bar_{t-1} + (1 - alpha) M_t on the float state, output
    M_bar_t >= tau_temp. A row the smoothing would leave all False (its enabled goal tokens moved
    from frame to frame) falls back to that frame's unsmoothed row, so no row is ever all False.
    """
    masks = masks.to(torch.bool)
    state = masks[..., 0, :, :].float()
    out = [masks[..., 0, :, :].clone()]
    for t in range(1, masks.shape[-3]):
        state = alpha * state + (1 - alpha) * masks[..., t, :, :].float()
        m = state >= tau_temp - 1e-6
        empty = ~m.any(-1, keepdim=True)
        out.append(torch.where(empty, masks[..., t, :, :], m))
    result = torch.stack(out, -3)
    return torch.where(result.any(-1, keepdim=True), result, torch.ones_like(result))
