"""Export a training checkpoint's EMA weights for inference (models.save_pretrained layout).

    OUT_DIR/model.safetensors   EMA weights in fp16 / bf16 / fp32
    OUT_DIR/config.json         {arch, model, tokenizer, dataset, diffusion, recipe, masks?, training}
    OUT_DIR/tokenizer/          a copy of the autoencoder tokenizer's folder (tokenizer.name autoencoder),
                                so the folder is self-contained; config.json's tokenizer.path is "tokenizer"

OUT_DIR is new or empty, or, with `overwrite=True` (`--overwrite`), an earlier export (its
config.json says so). An earlier export is never written into: the new one is built in a hidden
folder beside it (`.OUT_DIR.*.export.tmp`) and swapped in at the end (one atomic exchange on Linux,
else two renames), so a failed export leaves the earlier one whole, tokenizer/ included (another
run may train with tokenizer.path pointing into it). Without `overwrite` an earlier export is a
ConfigError: nothing in it is deleted or replaced unless asked.

`drnwm.models.from_pretrained(OUT_DIR)` loads it (it casts nothing: call `.float()` for fp32 math).
"""

from __future__ import annotations

import ctypes
import errno
import json
import os
import shutil
import tempfile
from pathlib import Path

import torch

from drnwm.errors import CheckpointError, ConfigError, OutputError
from drnwm.models import ACDiT, ACDiTConfig, CDiT, CDiTConfig, count_parameters, save_pretrained
from drnwm.tokenizers import tokenizer_fingerprint
from drnwm.train import checkpoint as ckpt_io
from drnwm.train.build import TOKENIZER_FINGERPRINT
from drnwm.utils.io import atomic_write_bytes, current_umask
from drnwm.utils.model_card import write_model_card
from drnwm.utils.resume import nonfinite_tensors

DTYPES = {"fp16": torch.float16, "bf16": torch.bfloat16, "fp32": torch.float32}
TOKENIZER_DIR = "tokenizer"
EXPORT_FILES = frozenset({"model.safetensors", "config.json", "README.md", TOKENIZER_DIR})
# files only a training run folder has (config.json is in both)
RUN_FILES = (ckpt_io.CHECKPOINT_NAME, ckpt_io.NUMBERED_DIR, "runs.jsonl", "metrics.jsonl", ckpt_io.LOCK_NAME)
TRAINING_STATES = ("train_state.pt", "finetune_state.pt")  # a tokenizer run's resume state, not needed to use it


def export_checkpoint(ckpt_path: str | Path, out_dir: str | Path, dtype: str = "fp16", which: str = "ema",
                      overwrite: bool = False) -> Path:
    """Write the EMA (or `which="model"`) weights of a drnwm training checkpoint to `out_dir`, with a
    model card (README.md). `ckpt_path` may be a run folder (its newest checkpoint). `out_dir` must
    be new or empty, or an earlier export and `overwrite` (it is then replaced as a whole, by a
    swap: see the module docstring): an export never writes into a run's or a tokenizer's files
    (a subfolder is fine). The tokenizer's files must still be those the model was trained with."""
    ckpt_path, out_dir = Path(ckpt_path), Path(out_dir)
    if ckpt_path.is_dir():
        ckpt_path = ckpt_io.latest_checkpoint(ckpt_path)
    run_dir = ckpt_path.parent.parent if ckpt_path.parent.name == ckpt_io.NUMBERED_DIR else ckpt_path.parent
    replacing = _check_out_dir(out_dir, run_dir, overwrite)
    if dtype not in DTYPES:
        raise ConfigError(f"--dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    if which not in ("ema", "model"):
        raise ConfigError(f"which must be ema or model, got {which!r}")
    ck = ckpt_io.load_checkpoint(ckpt_path)
    if not isinstance(ck.get(which), dict):
        raise CheckpointError(f"{ckpt_path} has no {which} weights")
    bad = nonfinite_tensors(ck[which])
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
    bad = nonfinite_tensors(model.state_dict())
    if bad:
        raise CheckpointError(f"{ckpt_path}: the {which} weights overflow {dtype} ({', '.join(bad[:5])}); "
                              "export with --dtype fp32 or bf16")
    extra = {**meta, "training": {"step": int(ck["step"]), "weights": which, "dtype": dtype,
                                  "final_loss": float(ck["history"][-1]) if ck["history"] else None,
                                  "config": ck["config"]}}
    tok = meta.get("tokenizer") or {}
    recorded = meta.get(TOKENIZER_FINGERPRINT)
    _check_tokenizer_target(out_dir, tok.get("path"), replacing)
    if recorded is not None:  # the tokenizer folder still holds the files the model was trained with
        now = tokenizer_fingerprint(tok)
        if now is not None and now != recorded:
            raise CheckpointError(f"{ckpt_path} was trained with another tokenizer than the one now in "
                                  f"{tok.get('path')} (its files' fingerprint was {recorded}, now {now}): the export "
                                  "would package a tokenizer the model never saw; restore that tokenizer, or retrain")
    # an earlier export is not touched until the new one is complete beside it
    target = _staging_folder(out_dir) if replacing else out_dir
    try:
        if tok.get("name") == "autoencoder":
            dst = target / TOKENIZER_DIR
            extra["tokenizer"] = {**tok, "path": copy_tokenizer_folder(tok.get("path"), dst, ckpt_path)}
            if recorded is not None and tokenizer_fingerprint({"path": str(dst)}) != recorded:
                raise CheckpointError(f"{tok.get('path')} changed while it was copied into {out_dir / TOKENIZER_DIR}: "
                                      "export again")
        out = save_pretrained(model, target, extra_config=extra)
        write_model_card(out, json.loads((out / "config.json").read_text()), count_parameters(model),
                         title=f"{cls_name} exported from {ckpt_path} (step {int(ck['step'])})")
        if replacing:
            shutil.rmtree(_swap_in(target, out_dir), ignore_errors=True)  # the earlier export
    finally:
        if replacing and target.exists():
            shutil.rmtree(target, ignore_errors=True)  # the new export, when anything failed
    return out_dir


def _is_temp(name: str) -> bool:
    return name.startswith(".") and name.endswith(".tmp")  # a killed atomic write's temp file


def _check_out_dir(out_dir: Path, run_dir: Path, overwrite: bool = False) -> bool:
    """OUT_DIR takes an export only when it is new or empty, or an earlier export and `overwrite`
    (then True: the caller builds the new export beside it and swaps it in): never a run folder
    (the export would overwrite its config.json), nor a folder of anything else (a tokenizer's
    config.json and README.md, the user's files), nor, unasked, an earlier export (its tokenizer/
    may be another run's tokenizer.path)."""
    if out_dir.resolve() == run_dir.resolve() or any((out_dir / n).exists() for n in RUN_FILES):
        raise ConfigError(f"{out_dir} is a training run folder: the export would overwrite its config.json; "
                          "export into another folder (a subfolder such as RUN/export is fine)")
    if out_dir.exists() and not out_dir.is_dir():
        raise ConfigError(f"{out_dir} is a file, not a folder: export into a new or empty folder")
    if not out_dir.is_dir():
        return False
    held = sorted(p.name for p in out_dir.iterdir() if not _is_temp(p.name))
    if not held:
        return False
    foreign = [n for n in held if n not in EXPORT_FILES]
    if not foreign:  # an earlier export is known by its config.json, nothing else
        try:
            c = json.loads((out_dir / "config.json").read_text())
            ours = isinstance(c, dict) and isinstance(c.get("training"), dict) and "arch" in c
        except (OSError, ValueError):
            ours = False
        if not ours:
            foreign = held
    if foreign:
        listed = ", ".join(foreign[:6]) + (" ..." if len(foreign) > 6 else "")
        raise ConfigError(f"{out_dir} holds files that are not a drnwm export ({listed}), which the export would "
                          "overwrite or mix with: export into a new or empty folder")
    if overwrite and out_dir.is_symlink():
        raise ConfigError(f"{out_dir} is a link to {os.path.realpath(out_dir)}: --overwrite replaces a folder by a "
                          "swap, so give the folder itself")
    if not overwrite:
        raise ConfigError(f"{out_dir} holds an earlier export ({', '.join(held)}): pass --overwrite to replace it as "
                          f"a whole (its {TOKENIZER_DIR}/ too, which another run's tokenizer.path may point at), or "
                          "export into a new folder")
    return True


def _staging_folder(out_dir: Path) -> Path:
    """A new hidden folder beside `out_dir` (same file system: the swap is a rename), with the mode
    a plain mkdir would give."""
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".export.tmp", dir=out_dir.parent))
        os.chmod(tmp, 0o777 & ~current_umask())
    except OSError as e:
        raise OutputError(f"cannot write beside {out_dir} (the new export is built there, then swapped in): "
                          f"{e.strerror or e}") from None
    return tmp


def _exchange(a: Path, b: Path) -> bool:
    """Swap the two paths in one step (Linux renameat2 RENAME_EXCHANGE); False where the system or
    the file system cannot."""
    try:
        renameat2 = ctypes.CDLL(None, use_errno=True).renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    renameat2.restype = ctypes.c_int
    at_fdcwd, rename_exchange = -100, 2
    if renameat2(at_fdcwd, os.fsencode(a), at_fdcwd, os.fsencode(b), rename_exchange) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP, errno.ENOTSUP):
        return False
    raise OSError(err, os.strerror(err), str(b))


def _swap_in(staged: Path, out_dir: Path) -> Path:
    """Put the complete export `staged` at `out_dir`; returns where the earlier export now is (for
    the caller to remove). Without an atomic exchange: two renames, the second undone if it fails,
    so the earlier export is never lost (a crash in between leaves it in `.OUT_DIR.*.earlier.tmp`)."""
    try:
        if _exchange(staged, out_dir):
            return staged
        earlier = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.", suffix=".earlier.tmp", dir=out_dir.parent))
        try:
            os.rename(out_dir, earlier)  # onto the empty folder: allowed
        except OSError:
            earlier.rmdir()
            raise
        try:
            os.rename(staged, out_dir)
        except OSError:
            os.rename(earlier, out_dir)
            raise
        return earlier
    except OSError as e:
        raise OutputError(f"cannot replace the earlier export {out_dir}: {e.strerror or e} (it is unchanged)") from None


def _check_tokenizer_target(out_dir: Path, tok_path: str | None, replacing: bool = False) -> None:
    """The export may not land on the tokenizer folder itself. Into a new or empty OUT_DIR (written
    in place) its tokenizer/ may not be the tokenizer folder either, nor a link into another folder;
    when `replacing` an earlier export the new one is built beside it, so a run trained with that
    export's tokenizer/ (the repo's configs point tokenizer.path there) copies it from there."""
    dst = out_dir / TOKENIZER_DIR
    if tok_path and Path(tok_path).exists():
        src = Path(tok_path).resolve()
        if out_dir.resolve() == src or (not replacing and dst.resolve() == src):
            raise ConfigError(f"{out_dir} would overwrite the tokenizer folder {tok_path}: export into another folder")
    if not replacing and (dst.is_symlink() or (dst.exists() and not dst.is_dir())):
        raise ConfigError(f"{dst} is a link or a file, not a folder of an earlier export: export into a new or "
                          "empty folder")


def copy_tokenizer_folder(src: str | None, dst: Path, ckpt_path) -> str:
    """Copy an autoencoder tokenizer's files (not its training states) into `dst` (a folder of a new
    export: nothing of an earlier one is ever written into or removed) atomically; returns the
    relative path."""
    if not src or not (Path(src) / "config.json").is_file():
        raise CheckpointError(f"{ckpt_path} was trained with the autoencoder tokenizer in {src}, which is gone: "
                              "the exported folder would not be usable (restore it, or retrain)")
    files = [f for f in sorted(Path(src).iterdir()) if f.is_file() and f.name not in TRAINING_STATES]
    for f in files:
        atomic_write_bytes(dst / f.name, f.read_bytes())
    return dst.name
