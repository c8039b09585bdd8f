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
import typing
from dataclasses import replace
from pathlib import Path

import torch
import torch.nn as nn
from safetensors.torch import load_file

from drnwm.errors import CheckpointError, ConfigError
from drnwm.models.acdit import ACDiT, ACDiTConfig
from drnwm.models.cdit import CDIT_CONFIGS, CDiT, CDiTConfig, cdit_config, cdit_param_count
from drnwm.utils.io import atomic_save_safetensors, atomic_write_json
from drnwm.utils.text import printable
from drnwm.utils.torch_load import load_error_reason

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
        raise CheckpointError(f"unreadable checkpoint {path}: {load_error_reason(e)}") from None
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


# The CDiT fields that no weight's shape determines: a foreign checkpoint without a recorded config
# gets them from a preset (num_heads) or NWM's values (the CDiTConfig defaults).
UNSEEN_FIELDS = ("num_heads", "rel_t_scale", "action_scale")
# Where `drnwm convert-nwm --to-nwm` records every CDiTConfig field in NWM's `args` Namespace.
ARGS_CONFIG_KEY = "cdit_config"


def _shape_fields(state: dict) -> dict:
    """The CDiTConfig fields a CDiT state dict's shapes determine."""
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
    return dict(input_size=grid * p, in_channels=in_ch, patch_size=p, hidden_size=hidden, depth=depth,
                mlp_ratio=fc1.shape[0] / hidden, context_size=pos.shape[0] - 1, learn_sigma=out_ch == 2 * in_ch)


def shape_config(state: dict) -> CDiTConfig:
    """The CDiTConfig of a state dict's shapes with one head: enough for its parameter count (which
    the head count does not change), not for building the model."""
    return CDiTConfig(**_shape_fields(state), num_heads=1)


def _arg(args, name: str):
    return args.get(name) if isinstance(args, dict) else getattr(args, name, None)


def _field_type_ok(value, tp) -> bool:
    """A recorded value against its CDiTConfig annotation (int, float, bool; the optional ray
    settings are CDiTConfig's own checks)."""
    if tp is bool:
        return isinstance(value, bool)
    if tp is int:
        return type(value) is int
    if tp is float:
        return type(value) in (int, float) and math.isfinite(value)
    return True


def recorded_cdit_config(args, source: str = "checkpoint") -> CDiTConfig | None:
    """The CDiTConfig a checkpoint's `args` records (written by `convert-nwm --to-nwm`), None when
    it records none (NWM's own checkpoints); a malformed record is a CheckpointError."""
    rec = _arg(args, ARGS_CONFIG_KEY)
    if rec is None:
        return None
    where = f"{source}: args.{ARGS_CONFIG_KEY}"
    if not isinstance(rec, dict):
        raise CheckpointError(f"{where} is a {type(rec).__name__}, expected a mapping of CDiT fields")
    hints = typing.get_type_hints(CDiTConfig)
    bad = [f"{k} = {printable(repr(v))[:40]}" for k, v in rec.items() if k in hints and not _field_type_ok(v, hints[k])]
    if bad:
        raise CheckpointError(f"{where}: wrong types ({'; '.join(bad[:4])})")
    small = [f"{k} = {rec[k]}" for k in ("input_size", "in_channels", "patch_size", "hidden_size", "depth", "num_heads")
             if k in rec and rec[k] < 1]
    if small:
        raise CheckpointError(f"{where}: {'; '.join(small)} (each must be >= 1)")
    try:
        return CDiTConfig.from_dict(rec)
    except ConfigError as e:
        raise CheckpointError(f"{where}: {e}") from None


def _heads_hint(fields: dict) -> str:
    return (f"pass the head count (`drnwm convert-nwm --num-heads N`, load_nwm_checkpoint(num_heads=N)) or the preset "
            f"(`--arch`, one of {', '.join(CDIT_CONFIGS)}); the shapes give hidden {fields['hidden_size']}, depth "
            f"{fields['depth']}, patch {fields['patch_size']}, mlp_ratio {fields['mlp_ratio']:g}")


def infer_cdit_config(state: dict, args=None, num_heads: int | None = None,
                      source: str = "checkpoint") -> CDiTConfig:
    """The CDiTConfig of an NWM-layout state dict. Every field the file's `args` records (a
    `convert-nwm --to-nwm` export), checked against the shapes; otherwise the shapes give the sizes
    and the head count, which no shape holds, is `num_heads`, else that of the preset whose
    width, depth, patch and MLP ratio the shapes match (the one `args.model` names, when it names
    one). Anything else is a CheckpointError naming the option to pass: a head count guessed from
    the width would load without an error and give other outputs."""
    if num_heads is not None and (type(num_heads) is not int or num_heads < 1):
        raise CheckpointError(f"num_heads must be an integer >= 1, got {num_heads!r}")
    fields = _shape_fields(state)
    recorded = recorded_cdit_config(args, source)
    if recorded is not None:
        width = round(fields["hidden_size"] * fields["mlp_ratio"])  # fc1's rows: the ratio is a rounded quotient
        differ = [f"{k} {getattr(recorded, k)!r} (weights: {v!r})" for k, v in fields.items()
                  if (int(recorded.hidden_size * recorded.mlp_ratio) != width if k == "mlp_ratio"
                      else getattr(recorded, k) != v)]
        if differ:
            raise CheckpointError(f"{source}: the config recorded in args.{ARGS_CONFIG_KEY} does not match its "
                                  f"weights: {'; '.join(differ)}")
        if num_heads is not None and num_heads != recorded.num_heads:
            raise CheckpointError(f"{source} records num_heads {recorded.num_heads}, not {num_heads}: leave "
                                  "--num-heads out for this file")
        return recorded
    if num_heads is not None:
        if fields["hidden_size"] % num_heads:
            raise CheckpointError(f"{source}: hidden size {fields['hidden_size']} is not a multiple of "
                                  f"num_heads {num_heads}")
        return CDiTConfig(**fields, num_heads=num_heads)
    core = ("hidden_size", "depth", "patch_size", "mlp_ratio")
    matches = [name for name, c in CDIT_CONFIGS.items() if all(getattr(c, k) == fields[k] for k in core)]
    named = _arg(args, "model")
    if named is not None and not (isinstance(named, str) and named in CDIT_CONFIGS):
        raise CheckpointError(f"{source}: its args name the model {printable(repr(named))[:80]}, not a preset, and "
                              f"it records no head count: {_heads_hint(fields)}")
    if named is not None and named not in matches:
        raise CheckpointError(f"{source}: its args name the preset {named}, whose shapes its weights do not have: "
                              f"{_heads_hint(fields)}")
    preset = named or (matches[0] if matches else None)
    if preset is None:
        raise CheckpointError(f"{source}: the head count is not in the file and its shapes match no preset: "
                              f"{_heads_hint(fields)}")
    return CDiTConfig(**fields, num_heads=CDIT_CONFIGS[preset].num_heads)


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
                        max_params: int | None = None, num_heads: int | None = None) -> CDiT:
    """An NWM `.pth.tar` -> CDiT in eval mode. `which` = "ema" (inference) or "model". Its config:
    `arch` (a preset name or a CDiTConfig), else `infer_cdit_config` (the config the file records,
    or the shapes with `num_heads` / a matching preset's head count).
    Refused (CheckpointError): an entry that is not a dict of tensors, non-finite weights, a model
    larger than `max_params` (default MAX_PARAMS / DRNWM_MAX_PARAMS), before it is built, an unknown
    head count, and an `arch` that contradicts what the file records."""
    if which not in ("ema", "model"):
        raise CheckpointError(f"which must be 'ema' or 'model', got {which!r}")
    if num_heads is not None and (type(num_heads) is not int or num_heads < 1):
        raise CheckpointError(f"num_heads must be an integer >= 1, got {num_heads!r}")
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
    source = f"{path} [{which}]"
    if arch is not None:
        cfg = cdit_config(arch) if isinstance(arch, str) else arch
        if num_heads is not None:
            cfg = replace(cfg, num_heads=num_heads)
        recorded = recorded_cdit_config(ckpt.get("args"), source)
        if recorded is not None:  # the options may only say what the file does not
            differ = [f"{k} {getattr(recorded, k)!r} (given: {getattr(cfg, k)!r})" for k in UNSEEN_FIELDS
                      if getattr(recorded, k) != getattr(cfg, k)]
            if differ:
                raise CheckpointError(f"{source} records another model than the one asked for: {'; '.join(differ)}")
    else:
        cfg = None
    check_model_size(cfg or shape_config(state), source, max_params)
    _refuse_nonfinite(state, source)
    if cfg is None:
        cfg = infer_cdit_config(state, ckpt.get("args"), num_heads, source)
        check_model_size(cfg, source, max_params)  # a recorded config may describe more than the shapes
    try:
        model = CDiT(cfg)
    except Exception as e:  # a recorded setting CDiTConfig lets through (e.g. an unusable ray camera)
        raise CheckpointError(f"{source}: invalid model description ({type(e).__name__}: {printable(e)})") from None
    load_state_strict(model, state, source)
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
# write the "tokenizer" and "dataset" sections (`drnwm.train.build.dataset_meta`); folders written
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
