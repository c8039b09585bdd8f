"""NWM checkpoints both ways (`drnwm convert-nwm`): `convert_nwm_checkpoint` turns an NWM
checkpoint into a drnwm model folder (model.safetensors + config.json + README.md);
`export_nwm_checkpoint` writes a drnwm CDiT in NWM's checkpoint layout (nwm-reference: a torch.save
dict {model, ema, opt, args, epoch, train_steps}, NWM's key names and shapes), so NWM's own
scripts load it."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from drnwm.errors import ConfigError
from drnwm.models import ACDiT, CDIT_CONFIGS, from_pretrained
from drnwm.models.cdit import count_parameters
from drnwm.models.checkpoint import ARGS_CONFIG_KEY, config_value, load_nwm_checkpoint, save_pretrained
from drnwm.tokenizers import build_tokenizer
from drnwm.utils.io import atomic_torch_save
from drnwm.utils.model_card import write_model_card
from drnwm.utils.text import printable


def _vae_latent_check(vae_path: Path, cfg, image_size: int | None) -> int:
    """Load the SD-VAE folder; its latent of an image_size frame must be the model's input.
    -> the image size (inferred from the VAE's downsampling when not given)."""
    tok = build_tokenizer({"name": "sd-vae", "path": str(vae_path)})
    if image_size is None:
        image_size = int(cfg.input_size) * int(tok._factor)
    got = tuple(int(v) for v in tok.latent_shape((image_size, image_size)))
    want = (int(cfg.in_channels), int(cfg.input_size), int(cfg.input_size))
    if got != want:
        raise ConfigError(f"the NWM model takes {want[0]}-channel {want[1]} x {want[2]} latents, but {image_size} px "
                          f"frames through the VAE in {vae_path} give {got[0]}-channel {got[1]} x {got[2]}")
    return image_size


# NWM-compatible CDiT settings (nwm-reference.md): anything else cannot be loaded by NWM's code.
NWM_SETTINGS = {"concat_context": False, "ray_embedding": False, "rel_t_scale": 128.0, "action_scale": 1.0,
                "learn_sigma": True}


# The files `convert-nwm IN OUT_DIR` writes into OUT_DIR.
MODEL_FOLDER_FILES = ("model.safetensors", "config.json", "README.md")


def _refuse_inside(out: Path, folder: Path, what: str) -> None:
    """ConfigError when writing `out` would write into `folder`: by its real path, or by its name in
    its real parent (what an atomic rename replaces)."""
    root = folder.resolve()
    for target in (out.resolve(), out.parent.resolve() / out.name):
        if target == root or root in target.parents:
            raise ConfigError(f"{out} is inside {what} {folder}: writing it there would replace that folder's "
                              "files; write it elsewhere")


def _is_model_config(path: Path) -> bool:
    try:
        config = json.loads(path.read_text()) if path.stat().st_size <= 16 * 2**20 else None
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(config, dict) and config.get("arch") in ("CDiT", "ACDiT") and "format_version" in config


def check_model_out_dir(out_dir: Path, inputs: tuple[Path, ...] = ()) -> None:
    """ConfigError unless `out_dir` may receive a model folder's files: none of them may be one of
    the `inputs`, and files of those names are replaced only in a model folder (a config.json
    written by save_pretrained), never in a tokenizer's, a VAE's, a run's or any other folder."""
    out_dir = Path(out_dir)
    for name in MODEL_FOLDER_FILES:
        target = out_dir / name
        for src in inputs:
            if Path(src).exists() and target.resolve() == Path(src).resolve():
                raise ConfigError(f"{src} is the {name} this command writes into {out_dir}: write into another folder")
    present = [name for name in MODEL_FOLDER_FILES if (out_dir / name).exists()]
    if present and not _is_model_config(out_dir / "config.json"):
        raise ConfigError(f"{out_dir} is not a drnwm model folder but holds {', '.join(present)}, which this command "
                          "would replace (a tokenizer, VAE or run folder?): write into a new folder")


def _check_nwm_tokenizer(model_dir: Path, config: dict, cfg) -> None:
    """NWM's scripts encode and decode frames with SD-VAE: a model on other inputs (pixels, another
    autoencoder's latents) would load there and produce garbage."""
    tok = config_value(config, "tokenizer")
    name = tok.get("name") if isinstance(tok, dict) else tok
    if tok is None and cfg.in_channels == 4:
        return  # an NWM checkpoint converted without --vae-path: SD-VAE latents
    if name in ("sd-vae", "sd_vae") and cfg.in_channels == 4:
        return
    what = (f"the {printable(name)} tokenizer" if tok is not None else "no tokenizer (= pixels)")
    raise ConfigError(f"{model_dir} uses {what} with {cfg.in_channels}-channel inputs: NWM's checkpoints take "
                      "4-channel SD-VAE latents (tokenizer sd-vae); only such a model can be exported to NWM's layout")


def export_nwm_checkpoint(model_dir: str | Path, out_path: str | Path) -> Path:
    """A save_pretrained CDiT folder -> NWM's `.pth.tar` layout. The folder's weights are written as
    both `model` and `ema` (fp32), `opt` is a fresh AdamW state (lr 8e-5, no weight decay: NWM's),
    `args` an argparse.Namespace naming the size preset and holding every CDiTConfig field
    (`args.cdit_config`: the head count is in no weight's shape, so the import reads it back).
    Refused (ConfigError): an AC-DiT; a CDiT with settings NWM's model does not have (concatenated
    context, other rel_t / action scales, no learned sigma); a model on other inputs than SD-VAE
    latents; an output inside the model's folder or its tokenizer's."""
    model_dir, out_path = Path(model_dir), Path(out_path)
    _refuse_inside(out_path, model_dir, "the model folder")
    model, config = from_pretrained(model_dir)
    if isinstance(model, ACDiT):
        raise ConfigError(f"{model_dir} holds an AC-DiT; NWM's checkpoint layout holds a CDiT only")
    cfg = model.cfg
    odd = [f"{k} = {getattr(cfg, k)!r} (NWM: {v!r})" for k, v in NWM_SETTINGS.items() if getattr(cfg, k) != v]
    if odd:
        raise ConfigError(f"{model_dir}: NWM's CDiT cannot hold this model: {'; '.join(odd)}")
    _check_nwm_tokenizer(model_dir, config, cfg)
    tok = config_value(config, "tokenizer")
    tok_path = tok.get("path") if isinstance(tok, dict) else None
    if isinstance(tok_path, str) and tok_path:
        # a relative path is the folder's own copy when there is one, else relative to here (as loading reads it)
        tok_dir = model_dir / tok_path if (model_dir / tok_path).is_dir() else Path(tok_path)
        if tok_dir.is_dir():
            _refuse_inside(out_path, tok_dir, "the model's tokenizer folder")
    model = model.float()
    preset = next((name for name, c in CDIT_CONFIGS.items()
                   if (c.hidden_size, c.depth, c.num_heads, c.patch_size, c.mlp_ratio) ==
                   (cfg.hidden_size, cfg.depth, cfg.num_heads, cfg.patch_size, cfg.mlp_ratio)), None)
    size = (config.get("dataset") or {}).get("image_size") if isinstance(config.get("dataset"), dict) else None
    size = size or config.get("image_size")
    state = {k: v.detach().clone().contiguous() for k, v in model.state_dict().items()}
    opt = torch.optim.AdamW(model.parameters(), lr=8e-5, weight_decay=0)
    steps = int((config.get("training") or {}).get("step") or 0)
    args = argparse.Namespace(model=preset or f"CDiT-custom (hidden {cfg.hidden_size}, depth {cfg.depth}, "
                                              f"{cfg.num_heads} heads)",
                              image_size=size, context_size=cfg.context_size, learn_sigma=cfg.learn_sigma,
                              **{ARGS_CONFIG_KEY: cfg.to_dict()},
                              exported_by="drnwm convert-nwm --to-nwm", source=str(model_dir))
    ckpt = {"model": state, "ema": {k: v.clone() for k, v in state.items()}, "opt": opt.state_dict(), "args": args,
            "epoch": 0, "train_steps": steps}
    atomic_torch_save(out_path, ckpt)
    return out_path


def convert_nwm_checkpoint(checkpoint: str | Path, out_dir: str | Path, *, which: str = "ema", arch: str | None = None,
                           num_heads: int | None = None, max_params: int | None = None,
                           vae_path: str | Path | None = None, image_size: int | None = None):
    """An NWM checkpoint (read safely, weights only) -> a drnwm model folder `out_dir` with a model
    card. vae_path: the SD-VAE folder recorded as the tokenizer, checked against the model's
    latents; image_size: the frame size it was trained at (default with vae_path: the latent size
    x the VAE's downsampling). -> (the model, the image size or None)."""
    checkpoint, out_dir = Path(checkpoint), Path(out_dir)
    check_model_out_dir(out_dir, (checkpoint,))
    model = load_nwm_checkpoint(checkpoint, which=which, arch=arch, num_heads=num_heads, max_params=max_params)
    extra: dict = {"source": {"nwm_checkpoint": str(checkpoint), "which": which}}
    if vae_path is not None:
        image_size = _vae_latent_check(Path(vae_path), model.cfg, image_size)
        extra["tokenizer"] = {"name": "sd-vae", "path": str(vae_path)}
    if image_size is not None:
        extra["image_size"] = int(image_size)
        extra["dataset"] = {"image_size": int(image_size), "context_size": int(model.cfg.context_size)}
    save_pretrained(model, out_dir, extra_config=extra)
    write_model_card(out_dir, json.loads((out_dir / "config.json").read_text()), count_parameters(model),
                     title=f"NWM CDiT converted from {checkpoint.name}")
    return model, image_size
