"""Model files: NWM checkpoint import (safe unpickling) and save_pretrained / from_pretrained.

NWM's checkpoint is a `torch.save` dict {model, ema, opt, args (argparse.Namespace), epoch,
train_steps[, scaler]}. It is read with `torch.load(weights_only=True)`, allowlisting only
argparse.Namespace: anything else a pickle references is refused with a CheckpointError naming it.
Our own format (diffusers style): DIR/model.safetensors + DIR/config.json.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from pathlib import Path

import torch
import torch.nn as nn

from drnwm.errors import CheckpointError
from drnwm.models.acdit import ACDiT, ACDiTConfig
from drnwm.models.cdit import CDIT_CONFIGS, CDiT, CDiTConfig, cdit_config
from drnwm.utils.io import atomic_save_safetensors, atomic_write_json

FORMAT_VERSION = 1
_SAFE_GLOBALS = [argparse.Namespace]


def read_nwm_file(path: str | Path) -> dict:
    """torch.load(weights_only=True) with argparse.Namespace allowlisted; CheckpointError otherwise."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint file not found: {path}")
    try:
        with torch.serialization.safe_globals(_SAFE_GLOBALS):
            obj = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:  # UnpicklingError for a disallowed global, RuntimeError for a bad zip
        text = str(e)
        found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if found:
            raise CheckpointError(f"refused checkpoint {path}: it references the global {found.group(1)}, which is "
                                  "not allowed (only tensors, containers and argparse.Namespace are loaded; "
                                  "it was not unpickled)") from None
        raise CheckpointError(f"unreadable checkpoint {path}: {text.splitlines()[0] if text else type(e).__name__}") from None
    if not isinstance(obj, dict):
        raise CheckpointError(f"{path}: expected a dict checkpoint, got {type(obj).__name__}")
    return obj


def strip_prefix(state: dict, prefix: str = "_orig_mod.") -> dict:
    """Remove torch.compile's `_orig_mod.` (and DDP's `module.`) key prefixes."""
    out = {}
    for k, v in state.items():
        for p in (prefix, "module."):
            if k.startswith(p):
                k = k[len(p):]
        out[k] = v
    return out


def infer_cdit_config(state: dict, args: argparse.Namespace | None = None) -> CDiTConfig:
    """CDiTConfig from a CDiT state dict's shapes. The head count is not in the shapes: it comes
    from the preset with the same width/depth, else `args.model` if it names a preset, else
    hidden // 64 (DiT's head width)."""
    try:
        pos = state["pos_embed"]
        proj = state["x_embedder.proj.weight"]
        final = state["final_layer.linear.weight"]
        fc1 = state["blocks.0.mlp.fc1.weight"]
    except KeyError as e:
        raise CheckpointError(f"not a CDiT state dict: key {e} is missing") from None
    hidden, p, in_ch = pos.shape[-1], proj.shape[-1], proj.shape[1]
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    grid = math.isqrt(pos.shape[1])
    out_ch = final.shape[0] // (p * p)
    fields = dict(input_size=grid * p, in_channels=in_ch, patch_size=p, hidden_size=hidden, depth=depth,
                  mlp_ratio=fc1.shape[0] / hidden, context_size=pos.shape[0] - 1, learn_sigma=out_ch == 2 * in_ch)
    for cfg in CDIT_CONFIGS.values():
        if cfg.hidden_size == hidden and cfg.depth == depth:
            return CDiTConfig(**{**fields, "num_heads": cfg.num_heads})
    name = getattr(args, "model", None)
    if isinstance(name, str) and name in CDIT_CONFIGS:
        return CDiTConfig(**{**fields, "num_heads": CDIT_CONFIGS[name].num_heads})
    if hidden % 64:
        raise CheckpointError(f"cannot infer the head count for hidden size {hidden}; pass arch=")
    return CDiTConfig(**{**fields, "num_heads": hidden // 64})


def load_state_strict(model: nn.Module, state: dict, source: str = "checkpoint") -> None:
    """Load with every key and shape checked; CheckpointError names missing/unexpected/mis-shaped keys."""
    own = model.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    misshaped = sorted(f"{k}: file {tuple(state[k].shape)} vs model {tuple(own[k].shape)}"
                       for k in set(own) & set(state) if tuple(state[k].shape) != tuple(own[k].shape))
    if missing or unexpected or misshaped:
        short = lambda xs: (", ".join(xs[:8]) + (f" ... (+{len(xs) - 8} more)" if len(xs) > 8 else "")) or "none"  # noqa: E731
        raise CheckpointError(f"{source} does not match the model: missing keys [{short(missing)}]; "
                              f"unexpected keys [{short(unexpected)}]; mis-shaped [{short(misshaped)}]")
    model.load_state_dict(state, strict=True)


def load_nwm_checkpoint(path: str | Path, which: str = "ema", arch: str | CDiTConfig | None = None) -> CDiT:
    """An NWM `.pth.tar` -> CDiT in eval mode. `which` = "ema" (inference) or "model"."""
    if which not in ("ema", "model"):
        raise CheckpointError(f"which must be 'ema' or 'model', got {which!r}")
    ckpt = read_nwm_file(path)
    if which not in ckpt:
        raise CheckpointError(f"{path} has no {which!r} entry (keys: {sorted(ckpt)})")
    state = strip_prefix(ckpt[which])
    if arch is None:
        cfg = infer_cdit_config(state, ckpt.get("args"))
    elif isinstance(arch, str):
        cfg = cdit_config(arch)
    else:
        cfg = arch
    model = CDiT(cfg)
    load_state_strict(model, state, f"{path} [{which}]")
    return model.eval()


def save_pretrained(model: CDiT, directory: str | Path, extra_config: dict | None = None) -> Path:
    """DIR/model.safetensors + DIR/config.json {format_version, arch, model, **extra_config}."""
    directory = Path(directory)
    if isinstance(model, ACDiT):
        arch, model_cfg = "ACDiT", model.ac_cfg.to_dict()
    elif isinstance(model, CDiT):
        arch, model_cfg = "CDiT", model.cfg.to_dict()
    else:
        raise CheckpointError(f"save_pretrained takes a CDiT or ACDiT, got {type(model).__name__}")
    extra = dict(extra_config or {})
    clash = {"format_version", "arch", "model"} & set(extra)
    if clash:
        raise CheckpointError(f"extra_config may not use the reserved keys {sorted(clash)}")
    atomic_save_safetensors(directory / "model.safetensors", model.state_dict(), metadata={"arch": arch})
    atomic_write_json(directory / "config.json", {"format_version": FORMAT_VERSION, "arch": arch,
                                                  "model": model_cfg, **extra})
    return directory


def from_pretrained(directory: str | Path, device: str | torch.device = "cpu") -> tuple[CDiT, dict]:
    """(model in eval mode, the config dict) from a save_pretrained folder."""
    from safetensors.torch import load_file

    directory = Path(directory)
    cfg_path, w_path = directory / "config.json", directory / "model.safetensors"
    for p in (cfg_path, w_path):
        if not p.is_file():
            raise CheckpointError(f"{p} not found: expected a folder written by save_pretrained "
                                  "(or convert an NWM checkpoint with `drnwm convert-nwm`)")
    try:
        config = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfg_path} is not valid JSON: {e}") from None
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        raise CheckpointError(f"{cfg_path}: expected an object with 'arch' and a 'model' object "
                              "(as written by save_pretrained)")
    arch = config.get("arch")
    if arch not in ("CDiT", "ACDiT"):
        raise CheckpointError(f"{cfg_path}: unknown arch {arch!r} (expected CDiT or ACDiT)")
    try:
        model_cfg = (CDiTConfig if arch == "CDiT" else ACDiTConfig).from_dict(config["model"])
        model = CDiT(model_cfg) if arch == "CDiT" else ACDiT(model_cfg)
    except CheckpointError:
        raise
    except Exception as e:  # unknown fields, wrong types or values in the model section
        raise CheckpointError(f"{cfg_path}: invalid 'model' section for {arch} ({type(e).__name__}: {e})") from None
    try:
        state = load_file(str(w_path))
    except Exception as e:
        raise CheckpointError(f"{w_path} is not a readable safetensors file: {e}") from None
    nonfinite = sorted(k for k, v in state.items() if v.is_floating_point() and not bool(torch.isfinite(v).all()))
    if nonfinite:
        raise CheckpointError(f"{w_path}: non-finite (NaN/inf) values in {', '.join(nonfinite[:8])}"
                              f"{' ...' if len(nonfinite) > 8 else ''}")
    load_state_strict(model, state, str(w_path))
    return model.to(device).eval(), config
