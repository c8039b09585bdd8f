"""The tokenizer interface the data layer's latent cache, the trainer and the rollouts use."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch


class Tokenizer:
    """encode: images (B, 3, H, W) in [-1, 1] -> latents (B, C, h, w); decode: the inverse,
    clipped to [-1, 1]."""

    name: str = "base"
    # Bound on |latent| known a priori (None = unbounded, as SD-VAE latents). Samplers clip their
    # x0 estimate to it: harmless for a good model, and it stops an under-trained one from
    # diverging to values no image can have.
    latent_bound: float | None = None

    def encode(self, images: torch.Tensor, sample: bool = False, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError

    def decode(self, latents: torch.Tensor) -> torch.Tensor:
        raise NotImplementedError

    def latent_shape(self, image_size: tuple[int, int] | int) -> tuple[int, int, int]:
        """(C, h, w) of the latent of an image of (H, W)."""
        raise NotImplementedError

    def config(self) -> dict:
        """Plain data that `build_tokenizer` turns back into this tokenizer."""
        raise NotImplementedError

    @staticmethod
    def _hw(image_size) -> tuple[int, int]:
        return (image_size, image_size) if isinstance(image_size, int) else (int(image_size[0]), int(image_size[1]))


def quiet_from_pretrained(cls, folder):
    """cls.from_pretrained(folder) from local files, without diffusers' "install accelerate"
    warning: noise for a user, and its handler may write to a stream that is gone (a closed
    capture stream under pytest), which printed a traceback into a one-line error."""
    # lazy: importing diffusers takes seconds; only the VAE tokenizers load with it
    from diffusers.utils import logging as diffusers_logging

    level = diffusers_logging.get_verbosity()
    diffusers_logging.set_verbosity_error()
    try:
        return cls.from_pretrained(str(folder), local_files_only=True)
    finally:
        diffusers_logging.set_verbosity(level)


# the files of a tokenizer folder that decide its latents and decodes: configs (scaling, shift,
# space-to-depth) and weights; READMEs and training states (train_state.pt) are left out
FINGERPRINT_SUFFIXES = (".json", ".safetensors", ".bin")


def tokenizer_fingerprint(spec: dict) -> str | None:
    """sha256 (hex, 32 chars) of the contents of the top-level config and weight files of the
    folder a tokenizer spec (`Tokenizer.config()`) loads from, by name; symlinks are followed (a
    Hugging Face snapshot links to its blobs). The same files anywhere give the same value; a
    folder retrained in place gives another. None for a tokenizer without files (pixel) or a
    folder that is not there."""
    path = spec.get("path") if isinstance(spec, dict) else None
    if not path or not Path(path).is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(Path(path).iterdir()):
        if f.suffix not in FINGERPRINT_SUFFIXES or not f.is_file():
            continue
        h.update(f.name.encode("utf-8", "surrogateescape") + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()[:32]
