"""Image <-> latent tokenizers: `pixel` (no weights) and `sd-vae` (diffusers AutoencoderKL)."""

from __future__ import annotations

from drnwm.errors import ConfigError
from drnwm.tokenizers.autoencoder import AutoencoderTokenizer
from drnwm.tokenizers.base import Tokenizer, tokenizer_fingerprint
from drnwm.tokenizers.pixel import PixelTokenizer
from drnwm.tokenizers.sd_vae import SD_VAE_SCALE, SDVAETokenizer


def build_tokenizer(cfg: dict) -> Tokenizer:
    """{"name": "pixel", "space_to_depth": 1} or {"name": "sd-vae", "path": LOCAL_DIR} or {"name": "autoencoder", "path": DIR}."""
    cfg = dict(cfg)
    name = cfg.pop("name", None)
    if name == "pixel":
        return PixelTokenizer(**cfg)
    if name in ("sd-vae", "sd_vae"):
        if "path" not in cfg:
            raise ConfigError("sd-vae tokenizer needs 'path': a local folder holding sd-vae-ft-ema")
        cfg.pop("scale", None)
        return SDVAETokenizer(**cfg)
    if name == "autoencoder":
        if not cfg.get("path"):
            raise ConfigError("autoencoder tokenizer needs 'path': a folder written by `drnwm tokenizer train`")
        return AutoencoderTokenizer(path=cfg["path"])
    raise ConfigError(f"unknown tokenizer {name!r}; use 'pixel', 'sd-vae' or 'autoencoder'")


__all__ = ["AutoencoderTokenizer", "PixelTokenizer", "SDVAETokenizer", "SD_VAE_SCALE", "Tokenizer", "build_tokenizer",
           "tokenizer_fingerprint"]
