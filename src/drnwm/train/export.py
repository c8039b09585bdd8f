"""Export a training checkpoint's EMA weights for inference (models.save_pretrained layout).

    OUT_DIR/model.safetensors   EMA weights in fp16 / bf16 / fp32
    OUT_DIR/config.json         {arch, model, tokenizer, dataset, diffusion, recipe, masks?, training}
    OUT_DIR/tokenizer/          a copy of the autoencoder tokenizer's folder (tokenizer.name autoencoder),
                                so the folder is self-contained; config.json's tokenizer.path is "tokenizer"

`drnwm.models.from_pretrained(OUT_DIR)` loads it (it casts nothing: call `.float()` for fp32 math).
"""

from __future__ import annotations

import json
from pathlib import Path

import torch

from drnwm.errors import CheckpointError, ConfigError
from drnwm.models import ACDiT, ACDiTConfig, CDiT, CDiTConfig, count_parameters, save_pretrained
from drnwm.train import checkpoint as ckpt_io
from drnwm.utils.io import atomic_write_bytes
from drnwm.utils.model_card import write_model_card

DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}


def export_checkpoint(ckpt_path: str | Path, out_dir: str | Path, dtype: str = "fp16", which: str = "ema") -> Path:
    """Write the EMA (or `which="model"`) weights of a drnwm training checkpoint to `out_dir`, with a
    model card (README.md). `ckpt_path` may be a run folder (its newest checkpoint). `out_dir` may
    not be a run folder: an export never writes into a run's files (a subfolder is fine)."""
    ckpt_path, out_dir = Path(ckpt_path), Path(out_dir)
    if ckpt_path.is_dir():
        ckpt_path = ckpt_io.latest_checkpoint(ckpt_path)
    run_dir = ckpt_path.parent.parent if ckpt_path.parent.name == ckpt_io.NUMBERED_DIR else ckpt_path.parent
    if out_dir.resolve() == run_dir.resolve() or (out_dir / ckpt_io.CHECKPOINT_NAME).exists():
        raise ConfigError(f"{out_dir} is a training run folder: the export would overwrite its config.json; "
                          "export into another folder (a subfolder such as RUN/export is fine)")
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
    out = save_pretrained(model, out_dir, extra_config=extra)
    write_model_card(out, json.loads((out / "config.json").read_text()), count_parameters(model),
                     title=f"{cls_name} exported from {ckpt_path} (step {int(ck['step'])})")
    return out


def copy_tokenizer_folder(src: str | None, dst: Path, ckpt_path) -> str:
    """Copy an autoencoder tokenizer's files into `dst` atomically; returns the relative path."""
    if not src or not (Path(src) / "config.json").is_file():
        raise CheckpointError(f"{ckpt_path} was trained with the autoencoder tokenizer in {src}, which is gone: "
                              "the exported folder would not be usable (restore it, or retrain)")
    for f in sorted(Path(src).iterdir()):
        if f.is_file() and f.name != "train_state.pt":
            atomic_write_bytes(dst / f.name, f.read_bytes())
    return dst.name
