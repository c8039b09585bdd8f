"""A world model made of two: one makes the anchors, the other fills the chunks.

DR-NWM's anchor-guided rollout has two kinds of model calls: anchors, jumped to one-shot from the
observations (no future anchor), and chunk frames, conditioned on the past context and a future
anchor. `AnchorSplitWorldModel` sends each request to one of two world models by that property:
requests without a future anchor (the anchors; frames after the last anchor; every request of the
AR and time schedules) to `anchor_model`, requests with one to `chunk_model`. It is a diagnostic:
giving an AC-DiT the anchors of another model separates how well it fills chunks from how good
its own anchors are (docs/rollout.md).

Per-request seeds make the result independent of how the requests are split between the two.
The tokenizer (the reference rows' round trip), the device and the epipolar-mask gate counts are
the chunk model's: the chunk frames are the only ones masks are built for.
"""

from __future__ import annotations

from typing import Sequence

import torch

from drnwm.errors import ConfigError
from drnwm.rollout.api import GenerationRequest, WorldModel
from drnwm.rollout.interactive import InteractiveMixin


class AnchorSplitWorldModel(InteractiveMixin, WorldModel):
    """anchor_model: the world model for requests without a future anchor; chunk_model: for the
    requests with one. Both must consume and produce frames of the same size."""

    def __init__(self, anchor_model: WorldModel, chunk_model: WorldModel, *, anchor_name: str = "anchor model",
                 chunk_name: str = "chunk model"):
        a, c = getattr(anchor_model, "image_size", None), getattr(chunk_model, "image_size", None)
        if a is not None and c is not None and tuple(a) != tuple(c):
            raise ConfigError(f"the anchor model works on {tuple(a)} frames, the chunk model on {tuple(c)}: "
                              "they must take frames of the same size")
        self.anchor_model, self.chunk_model = anchor_model, chunk_model
        self.image_size = c if c is not None else a
        self.supports_future = bool(getattr(chunk_model, "supports_future", False))
        sizes = [m for m in (anchor_model.max_batch, chunk_model.max_batch) if m]
        self.max_batch = min(sizes) if sizes else None
        self.notes = [f"anchors (requests without a future anchor) from {anchor_name}; "
                      f"chunk frames from {chunk_name}"]
        self.notes += [f"{anchor_name}: {n}" for n in getattr(anchor_model, "notes", [])]
        self.notes += list(getattr(chunk_model, "notes", []))

    # the chunk model's tokenizer, device and mask statistics stand for the pair (module docstring)
    def __getattr__(self, name):
        if name in ("tokenizer", "device", "dtype", "spacing", "use_masks"):
            return getattr(self.__dict__["chunk_model"], name)
        if name == "mask_stats":
            return getattr(self.__dict__["chunk_model"], "mask_stats", None)
        raise AttributeError(name)

    def __setattr__(self, name, value):
        if name == "mask_stats":
            setattr(self.chunk_model, name, value)
        else:
            super().__setattr__(name, value)

    def generate(self, requests: Sequence[GenerationRequest], generator: torch.Generator | None = None) -> list[torch.Tensor]:
        out: list[torch.Tensor | None] = [None] * len(requests)
        for model, want_future in ((self.anchor_model, False), (self.chunk_model, True)):
            picked = [i for i, r in enumerate(requests) if (r.future is not None) == want_future]
            if picked:
                for i, frames in zip(picked, model.generate([requests[i] for i in picked], generator=generator)):
                    out[i] = frames
        return out
