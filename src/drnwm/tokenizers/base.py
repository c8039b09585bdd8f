"""The tokenizer interface the data layer's latent cache, the trainer and the rollouts use."""

from __future__ import annotations

import hashlib
from pathlib import Path

import torch

from drnwm.errors import MissingWeightsError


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



def load_autoencoder_kl(path, what: str, how_to: str, errors: tuple[type[BaseException], ...] = (OSError,)):
    """The diffusers AutoencoderKL saved in the folder `path`; a MissingWeightsError naming `what`
    and `how_to` (how to get one) when the folder has no config.json or loading it raises `errors`."""
    # lazy: importing diffusers takes seconds; only the VAE tokenizers load with it
    from diffusers import AutoencoderKL

    folder = Path(path) if path is not None else None
    if folder is None or not (folder / "config.json").is_file():
        raise MissingWeightsError(f"{what} not found in {folder} (no config.json): {how_to}")
    try:
        return quiet_from_pretrained(AutoencoderKL, folder)
    except errors as e:
        raise MissingWeightsError(f"{what} in {folder} could not be loaded ({e}): {how_to}") from None

# The files of a tokenizer folder that decide its latents and decodes, and only those: the
# diffusers config (architecture, scaling_factor, shift_factor), our tokenizer.json (space_to_depth;
# `drnwm tokenizer train` writes it with the weights) and the weight files. Anything else a folder
# may hold (README.md, training states such as train_state.pt, the user's notes.json) is left out:
# an extra file changes no latent, and counting it refused --resume and export of every model
# trained with the folder. For the folders drnwm writes (and Hugging Face VAE snapshots) this is
# the same set of files as the earlier rule (every top-level *.json / *.safetensors / *.bin), so
# the fingerprints recorded before stay valid.
FINGERPRINT_FILES = ("config.json", "tokenizer.json")
FINGERPRINT_WEIGHT_SUFFIXES = (".safetensors", ".bin")


def _defines_tokenizer(f: Path) -> bool:
    return f.name in FINGERPRINT_FILES or f.suffix in FINGERPRINT_WEIGHT_SUFFIXES


def tokenizer_fingerprint(spec: dict) -> str | None:
    """sha256 (hex, 32 chars) of the contents of the files that define the tokenizer a spec
    (`Tokenizer.config()`) loads from (top level of its folder: config.json, tokenizer.json and the
    weight files *.safetensors / *.bin, by name); symlinks are followed (a Hugging Face snapshot
    links to its blobs). The same files anywhere give the same value; a folder retrained in place
    gives another; other files (a README, notes, training states) do not count. None for a
    tokenizer without files (pixel) or a folder that is not there."""
    path = spec.get("path") if isinstance(spec, dict) else None
    if not path or not Path(path).is_dir():
        return None
    h = hashlib.sha256()
    for f in sorted(Path(path).iterdir()):
        if not _defines_tokenizer(f) or not f.is_file():
            continue
        h.update(f.name.encode("utf-8", "surrogateescape") + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
        h.update(b"\0")
    return h.hexdigest()[:32]
