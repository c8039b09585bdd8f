"""LoFTR through kornia (the paper's matcher), loaded from a local state dict only."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as Fnn

from drnwm.errors import MissingWeightsError
from drnwm.matching.base import Matcher
from drnwm.matching.filters import ConfidenceFilter
from drnwm.utils.torch_load import load_weights_only

_HOW_TO_GET = (
    "download kornia's LoFTR 'outdoor' weights (loftr_outdoor.ckpt, linked from kornia.feature.LoFTR's "
    "documentation) on a machine with network access, and pass its path (a state dict, or a Lightning "
    "checkpoint with a 'state_dict' entry)"
)


class LoFTRMatcher(Matcher):
    """kornia.feature.LoFTR(pretrained=None) with weights from `weights_path` (torch.load with
    weights_only=True), matches with confidence >= `threshold` (the paper: 0.8).

    Images are converted to grayscale in [0, 1] and resized so both sides are multiples of 8
    (LoFTR's coarse stride); keypoints are mapped back to the input pixel grid.
    """

    name = "loftr"

    def __init__(self, weights_path: str | Path, threshold: float = 0.8, device: str | None = None,
                 filters=()):
        super().__init__([ConfidenceFilter(threshold), *filters])
        # lazy: kornia takes ~0.2 s to import; only LoFTR needs it
        from kornia.feature import LoFTR

        self.weights_path, self.threshold = Path(weights_path), threshold
        if not self.weights_path.is_file():
            raise MissingWeightsError(f"LoFTR weights not found at {self.weights_path}: {_HOW_TO_GET}")
        state = load_weights_only(self.weights_path, MissingWeightsError, "LoFTR weights")
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
        self.device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        self.model = LoFTR(pretrained=None)
        try:
            self.model.load_state_dict(state)
        except (RuntimeError, TypeError) as e:
            raise MissingWeightsError(f"{self.weights_path} is not a LoFTR state dict ({e}); {_HOW_TO_GET}") from e
        self.model.eval().to(self.device)

    def spec(self) -> dict:
        return {"name": self.name, "weights_path": str(self.weights_path), "threshold": self.threshold}

    def _prep(self, img: np.ndarray) -> tuple[torch.Tensor, float, float]:
        H, W = img.shape[:2]
        gray = torch.from_numpy(img).float().mean(-1)[None, None] / 255.0
        H8, W8 = max(8, round(H / 8) * 8), max(8, round(W / 8) * 8)
        if (H8, W8) != (H, W):
            gray = Fnn.interpolate(gray, size=(H8, W8), mode="bilinear", align_corners=False)
        return gray.to(self.device), W / W8, H / H8

    @torch.no_grad()
    def _match_raw(self, img_a, img_b):
        ga, sxa, sya = self._prep(img_a)
        gb, sxb, syb = self._prep(img_b)
        out = self.model({"image0": ga, "image1": gb})
        ka = out["keypoints0"].float().cpu().numpy()
        kb = out["keypoints1"].float().cpu().numpy()
        # pixel centres at integers: u = s (u' + 0.5) - 0.5
        ka = np.stack([(ka[:, 0] + 0.5) * sxa - 0.5, (ka[:, 1] + 0.5) * sya - 0.5], -1)
        kb = np.stack([(kb[:, 0] + 0.5) * sxb - 0.5, (kb[:, 1] + 0.5) * syb - 0.5], -1)
        return ka, kb, out["confidence"].float().cpu().numpy()
