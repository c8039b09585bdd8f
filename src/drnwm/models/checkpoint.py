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
import os
import re
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file

from drnwm.errors import CheckpointError
from drnwm.models.acdit import ACDiT, ACDiTConfig
from drnwm.models.cdit import CDIT_CONFIGS, CDiT, CDiTConfig, cdit_config, cdit_param_count
from drnwm.utils.io import atomic_save_safetensors, atomic_write_json
from drnwm.utils.text import printable

FORMAT_VERSION = 1
_SAFE_GLOBALS = [argparse.Namespace]
# Largest model built from a file's description (config.json or an NWM checkpoint's shapes) before
# any memory is allocated: CDiT-XL/2 has ~1e9 parameters. DRNWM_MAX_PARAMS or max_params= raise it.
MAX_PARAMS = 4 * 10**9


def _max_params(override: int | None) -> int:
    if override is not None:
        return int(override)
    env = os.environ.get("DRNWM_MAX_PARAMS")
    if env:
        try:
            return int(float(env))
        except ValueError:
            raise CheckpointError(f"DRNWM_MAX_PARAMS must be a number, got {env!r}") from None
    return MAX_PARAMS


def check_model_size(cfg: CDiTConfig | ACDiTConfig, source: str, max_params: int | None = None) -> int:
    """Refuse (CheckpointError) a model whose analytic parameter count exceeds the limit, before it
    is built; returns the count (for an ACDiTConfig: its CDiT part, a lower bound)."""
    cdit = cfg.cdit if isinstance(cfg, ACDiTConfig) else cfg
    try:
        n = cdit_param_count(cdit)
    except Exception as e:
        raise CheckpointError(f"{source}: invalid model description ({type(e).__name__}: {e})") from None
    limit = _max_params(max_params)
    if n <= 0 or min(cdit.depth, cdit.hidden_size, cdit.input_size, cdit.patch_size, cdit.in_channels) < 1:
        raise CheckpointError(f"{source}: invalid model description (hidden {cdit.hidden_size}, depth {cdit.depth}, "
                              f"input {cdit.input_size}, patch {cdit.patch_size}, channels {cdit.in_channels}: "
                              "each must be >= 1)")
    if n > limit:
        raise CheckpointError(
            f"{source} describes a model of {'at least ' if isinstance(cfg, ACDiTConfig) else ''}{n:.3g} parameters "
            f"(hidden {cdit.hidden_size}, depth {cdit.depth}, input {cdit.input_size}); the limit is {limit:.3g} "
            "(set DRNWM_MAX_PARAMS to allow a larger model); nothing was allocated")
    return n


def _global_refused(text: str) -> str | None:
    """The global torch's weights-only unpickler refused, from its message (several wordings)."""
    found = re.search(r"GLOBAL (\S+)", text)
    return found.group(1).rstrip(".,:") if found else None


def _torch_reason(text: str) -> str:
    """torch's load error without its advice to retry with the unrestricted unpickler (never do that)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    lines = [ln for ln in lines if not ln.startswith(("Weights only load failed", "Check the documentation"))
             and "weights_only" not in ln]
    return lines[0] if lines else "not a torch checkpoint"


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
        refused = _global_refused(text)
        if refused is None:
            try:  # torch's wording changes between versions: ask it which globals it does not allow
                with torch.serialization.safe_globals(_SAFE_GLOBALS):
                    unsafe = torch.serialization.get_unsafe_globals_in_checkpoint(path)
                refused = ", ".join(unsafe) or None
            except Exception:
                refused = None
        if refused:
            raise CheckpointError(f"refused checkpoint {path}: it references the global {printable(refused)}, which "
                                  "is not allowed (only tensors, containers and argparse.Namespace are loaded; "
                                  "it was not unpickled)") from None
        raise CheckpointError(f"unreadable checkpoint {path}: "
                              f"{printable(_torch_reason(text)) if text else type(e).__name__}") from None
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
        raise CheckpointError(f"not a CDiT state dict: key {printable(e)} is missing") from None
    if pos.dim() != 3 or proj.dim() != 4 or final.dim() != 2 or fc1.dim() != 2:
        raise CheckpointError(f"not a CDiT state dict: pos_embed {tuple(pos.shape)}, x_embedder.proj.weight "
                              f"{tuple(proj.shape)}, final_layer.linear.weight {tuple(final.shape)}, "
                              f"blocks.0.mlp.fc1.weight {tuple(fc1.shape)} have the wrong number of dimensions")
    hidden, p, in_ch = pos.shape[-1], proj.shape[-1], proj.shape[1]
    try:
        depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    except ValueError:
        raise CheckpointError("not a CDiT state dict: a 'blocks.N.' key has no block number") from None
    if hidden < 1 or p < 1 or in_ch < 1:
        raise CheckpointError(f"not a CDiT state dict: hidden {hidden}, patch {p}, channels {in_ch}")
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


def _nonfinite_keys(state: dict) -> list[str]:
    return sorted(k for k, v in state.items()
                  if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v).all()))


def _refuse_nonfinite(state: dict, source: str) -> None:
    bad = _nonfinite_keys(state)
    if bad:
        raise CheckpointError(f"{source}: non-finite (NaN/inf) values in {printable(', '.join(bad[:8]))}"
                              f"{f' ... (+{len(bad) - 8} more)' if len(bad) > 8 else ''}; refusing these weights")


def load_nwm_checkpoint(path: str | Path, which: str = "ema", arch: str | CDiTConfig | None = None,
                        max_params: int | None = None) -> CDiT:
    """An NWM `.pth.tar` -> CDiT in eval mode. `which` = "ema" (inference) or "model".
    Refused (CheckpointError): an entry that is not a dict of tensors, non-finite weights, and a
    model larger than `max_params` (default MAX_PARAMS / DRNWM_MAX_PARAMS), before it is built."""
    if which not in ("ema", "model"):
        raise CheckpointError(f"which must be 'ema' or 'model', got {which!r}")
    ckpt = read_nwm_file(path)
    if which not in ckpt:
        raise CheckpointError(f"{path} has no {which!r} entry (keys: {printable(sorted(map(str, ckpt)))})")
    entry = ckpt[which]
    if not isinstance(entry, dict):
        raise CheckpointError(f"{path}: the {which!r} entry is a {type(entry).__name__}, expected a state dict "
                              "(parameter name -> tensor)")
    not_tensors = sorted(str(k) for k, v in entry.items() if not isinstance(k, str) or not isinstance(v, torch.Tensor))
    if not_tensors:
        raise CheckpointError(f"{path}: the {which!r} entry holds non-tensor values or non-string keys "
                              f"({printable(', '.join(not_tensors[:8]))})")
    state = strip_prefix(entry)
    if arch is None:
        cfg = infer_cdit_config(state, ckpt.get("args"))
    elif isinstance(arch, str):
        cfg = cdit_config(arch)
    else:
        cfg = arch
    check_model_size(cfg, f"{path} [{which}]", max_params)
    _refuse_nonfinite(state, f"{path} [{which}]")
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
    _refuse_nonfinite(model.state_dict(), f"save_pretrained({directory})")
    extra = dict(extra_config or {})
    clash = {"format_version", "arch", "model"} & set(extra)
    if clash:
        raise CheckpointError(f"extra_config may not use the reserved keys {sorted(clash)}")
    atomic_save_safetensors(directory / "model.safetensors", model.state_dict(), metadata={"arch": arch})
    atomic_write_json(directory / "config.json", {"format_version": FORMAT_VERSION, "arch": arch,
                                                  "model": model_cfg, **extra})
    return directory


# Where a setting sits in a checkpoint folder's config.json, first path first: training exports
# write the "tokenizer" and "dataset" sections (`drnwm.train.recipes.dataset_meta`); folders written
# by hand or by tests may hold the value at the top level.
CONFIG_PATHS: dict[str, tuple[str, ...]] = {
    "tokenizer": ("tokenizer",),
    "image_size": ("image_size", "dataset.image_size"),
    "metric_waypoint_spacing": ("metric_waypoint_spacing", "dataset.metric_waypoint_spacing"),
    # the latent side and patch of the backbone (an AC-DiT's config nests its CDiT's)
    "input_size": ("model.cdit.input_size", "model.input_size"),
    "patch_size": ("model.cdit.patch_size", "model.patch_size"),
}


def config_value(config: dict | None, name: str, default=None):
    """The value of setting `name` in a checkpoint config, read at its known paths (CONFIG_PATHS;
    a dotted path of its own also works), not found by searching the nested blob (`image_size`
    appears in more than one section). None values count as absent."""
    for path in CONFIG_PATHS.get(name, (name,)):
        node = config
        for part in path.split("."):
            node = node.get(part) if isinstance(node, dict) else None
        if node is not None:
            return node
    return default


def from_pretrained(directory: str | Path, device: str | torch.device = "cpu",
                    max_params: int | None = None) -> tuple[CDiT, dict]:
    """(model in eval mode, the config dict) from a save_pretrained folder. A config.json describing
    a model larger than `max_params` (default MAX_PARAMS / DRNWM_MAX_PARAMS) is refused unbuilt."""
    directory = Path(directory)
    cfg_path, w_path = directory / "config.json", directory / "model.safetensors"
    for p in (cfg_path, w_path):
        if not p.is_file():
            raise CheckpointError(f"{p} not found: expected a folder written by save_pretrained "
                                  "(or convert an NWM checkpoint with `drnwm convert-nwm`)")
    try:
        if cfg_path.stat().st_size > 16 * 2**20:
            raise CheckpointError(f"{cfg_path}: {cfg_path.stat().st_size} bytes, more than any config.json (16 MiB)")
        config = json.loads(cfg_path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{cfg_path} is not valid JSON: {e}") from None
    except RecursionError:  # [[[[...]]]] nested 10**5 deep
        raise CheckpointError(f"{cfg_path} is not valid JSON: nested too deeply") from None
    if not isinstance(config, dict) or not isinstance(config.get("model"), dict):
        raise CheckpointError(f"{cfg_path}: expected an object with 'arch' and a 'model' object "
                              "(as written by save_pretrained)")
    arch = config.get("arch")
    if arch not in ("CDiT", "ACDiT"):
        raise CheckpointError(f"{cfg_path}: unknown arch {arch!r} (expected CDiT or ACDiT)")
    try:
        model_cfg = (CDiTConfig if arch == "CDiT" else ACDiTConfig).from_dict(config["model"])
        check_model_size(model_cfg, str(cfg_path), max_params)
        model = CDiT(model_cfg) if arch == "CDiT" else ACDiT(model_cfg)
    except CheckpointError:
        raise
    except Exception as e:  # unknown fields, wrong types or values in the model section
        raise CheckpointError(f"{cfg_path}: invalid 'model' section for {arch} ({type(e).__name__}: {e})") from None
    try:
        state = load_file(str(w_path))
    except Exception as e:
        raise CheckpointError(f"{w_path} is not a readable safetensors file: {e}") from None
    _refuse_nonfinite(state, str(w_path))
    load_state_strict(model, state, str(w_path))
    return model.to(device).eval(), config
