"""The acdit recipe's sample mixture: anchor samples and chunk samples in one dataset.

`MixtureSamples` draws, per index, whether it is a chunk sample (and of which chunk length) or an
anchor sample; `collate_mixture` batches each kind on its own, so a batch is
{"anchor": batch | None, "chunk": batch | None, ["chunk<K>": batch, ...], "n": number of samples}.
"""

from __future__ import annotations

import numpy as np
import torch
from torch.utils.data import Dataset

from drnwm.data.samples import collate_dicts

# seeds the anchor-or-chunk draw; distinct from the salts of the losses' noise, timestep and VAE
# draws (train.losses.common: 1, 2, 3)
_SALT_KIND = 4


class MixtureSamples(Dataset):
    """Index i is a chunk sample with probability `chunk_fraction` (seeded by (seed, epoch, i)),
    else an anchor sample; the item gets `kind` = "chunk" | "anchor". `chunks` may be a list of
    chunk datasets of different chunk lengths: a chunk sample then comes from one of them, drawn
    uniformly (seeded the same way), with kind "chunk" for the first and "chunk<K>" for the others,
    so that a batch's chunk samples of one length collate together."""

    def __init__(self, anchors, chunks, chunk_fraction: float, seed: int):
        self.chunk_parts = list(chunks) if isinstance(chunks, (list, tuple)) else [chunks]
        self.anchors, self.chunks = anchors, self.chunk_parts[0]
        self.p, self.seed, self.epoch = chunk_fraction, seed, 0
        self.kinds = ["chunk"] + [f"chunk{part.chunks.chunk_size if hasattr(part, 'chunks') else part.chunk_size}"
                                  for part in self.chunk_parts[1:]]
        self.n = len(anchors) + len(self.chunks)

    def __len__(self) -> int:
        return self.n

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)
        for part in (self.anchors, *self.chunk_parts):
            part.set_epoch(epoch)

    def __getitem__(self, i: int) -> dict:
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, _SALT_KIND, self.epoch, int(i)]))
        u = rng.random()
        if u < self.p:
            j = int(rng.integers(len(self.chunk_parts))) if len(self.chunk_parts) > 1 else 0
            part = self.chunk_parts[j]
            return {**part[i % len(part)], "kind": self.kinds[j]}
        return {**self.anchors[i % len(self.anchors)], "kind": "anchor"}


def collate_mixture(items: list[dict]) -> dict:
    """-> {"anchor": batch | None, "chunk": batch | None, ["chunk<K>": batch, ...] "n": number of samples}."""
    out = {"n": torch.tensor(len(items))}
    kinds = ["anchor", "chunk"] + sorted({it["kind"] for it in items} - {"anchor", "chunk"})
    for kind in kinds:
        part = [{k: v for k, v in it.items() if k != "kind"} for it in items if it["kind"] == kind]
        out[kind] = collate_dicts(part) if part else None
    return out


def chunk_batches(batch: dict) -> list[dict]:
    """The chunk sub-batches of a mixture batch (one per chunk length present)."""
    return [v for k, v in batch.items() if k.startswith("chunk") and v is not None]


def mask_gating_stats(batch: dict) -> dict:
    """{"mask_gated_share": (gated triplets, triplets)} of a mixture batch's chunk samples (empty
    when it has none): the training side of the gated share every eval run reports."""
    parts = [c for c in chunk_batches(batch) if "mask_gated" in c]
    if not parts:
        return {}
    return {"mask_gated_share": (float(sum(c["mask_gated"].sum() for c in parts)),
                                 float(sum(c["mask_gated"].numel() for c in parts)))}
