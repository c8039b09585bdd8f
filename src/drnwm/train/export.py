"""Export a training checkpoint's EMA weights for inference (models.save_pretrained layout).

    OUT_DIR/model.safetensors   EMA weights in fp16 / bf16 / fp32
    OUT_DIR/config.json         {arch, model, tokenizer, dataset, diffusion, recipe, masks?, training}
    OUT_DIR/tokenizer/          a copy of the autoencoder tokenizer's folder (tokenizer.name autoencoder),
                                so the folder is self-contained; config.json's tokenizer.path is "tokenizer"

`drnwm.models.from_pretrained(OUT_DIR)` loads it (it casts nothing: call `.float()` for fp32 math).
"""

from __future__ import annotations

from pathlib import Path

import torch

from drnwm.errors import CheckpointError, ConfigError
from drnwm.train import checkpoint as ckpt_io

DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}


def export_checkpoint(ckpt_path: str | Path, out_dir: str | Path, dtype: str = "fp16", which: str = "ema") -> Path:
    """Write the EMA (or `which="model"`) weights of a drnwm training checkpoint to `out_dir`."""
    from drnwm.models import ACDiT, ACDiTConfig, CDiT, CDiTConfig, save_pretrained

    if dtype not in DTYPES:
        raise ConfigError(f"--dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if which not in ("ema", "model"):
        raise ConfigError(f"which must be ema or model, got {which!r}")
    ck = ckpt_io.load_checkpoint(ckpt_path)
    if not isinstance(ck.get(which), dict):
        raise CheckpointError(f"{ckpt_path} has no {which} weights")
    bad = ckpt_io.nonfinite_tensors(ck[which])
    if bad:
        raise CheckpointError(f"{ckpt_path}: the {which} weights hold NaN or infinite values "
                              f"({', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''}); refusing to export them")
    meta = dict(ck.get("dataset_meta") or {})
    spec = meta.pop("model", None)
    if not spec:
        raise CheckpointError(f"{ckpt_path} has no model description (dataset_meta.model)")
    cls_name, mcfg = spec["class"], dict(spec["config"])
    if cls_name == "CDiT":
        mcfg["grad_checkpointing"] = False
        model = CDiT(CDiTConfig.from_dict(mcfg))
    elif cls_name == "ACDiT":
        mcfg["cdit"] = {**mcfg["cdit"], "grad_checkpointing": False}
        model = ACDiT(ACDiTConfig.from_dict(mcfg))
    else:
        raise CheckpointError(f"{ckpt_path}: unknown model class {cls_name!r}")
    try:
        model.load_state_dict(ckpt_io.strip_prefix(ck[which]))
    except RuntimeError as e:
        raise CheckpointError(f"{ckpt_path}: {which} weights do not fit {cls_name}: {e}") from None
    model = model.to(DTYPES[dtype]).eval()
    bad = ckpt_io.nonfinite_tensors(model.state_dict())
    if bad:
        raise CheckpointError(f"{ckpt_path}: the {which} weights overflow {dtype} ({', '.join(bad[:5])}); "
                              "export with --dtype fp32 or bf16")
    extra = {**meta, "training": {"step": int(ck["step"]), "weights": which, "dtype": dtype,
                                  "final_loss": float(ck["history"][-1]) if ck["history"] else None,
                                  "config": ck["config"]}}
    tok = meta.get("tokenizer") or {}
    if tok.get("name") == "autoencoder":
        extra["tokenizer"] = {**tok, "path": copy_tokenizer_folder(tok.get("path"), Path(out_dir) / "tokenizer", ckpt_path)}
    return save_pretrained(model, out_dir, extra_config=extra)


def copy_tokenizer_folder(src: str | None, dst: Path, ckpt_path) -> str:
    """Copy an autoencoder tokenizer's files into `dst` atomically; returns the relative path."""
    from drnwm.utils.io import atomic_write_bytes

    if not src or not (Path(src) / "config.json").is_file():
        raise CheckpointError(f"{ckpt_path} was trained with the autoencoder tokenizer in {src}, which is gone: "
                              "the exported folder would not be usable (restore it, or retrain)")
    for f in sorted(Path(src).iterdir()):
        if f.is_file() and f.name != "train_state.pt":
            atomic_write_bytes(dst / f.name, f.read_bytes())
    return dst.name
