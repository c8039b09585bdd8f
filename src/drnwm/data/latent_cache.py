"""Pre-encoded latents: sharded safetensors files, one shard per group of trajectories.

Layout of a cache folder:
  manifest.json          {"key", "tokenizer", "tokenizer_files", "transform", "dtype",
                          "shards": [{"file", "trajectories"}], "complete": [shard files written],
                          "shard_bytes": {shard file: size in bytes when written and verified},
                          "inputs": {trajectory: fingerprint of its frames and pose file}}
  shard-00000.safetensors  one tensor per trajectory, named by the trajectory, (T, C, h, w)
The key hashes the tokenizer config, the image transform and the dtype: a cache is only reused for
the same encoding. Each trajectory's inputs are fingerprinted (drnwm.data.fingerprint: size and
mtime of every frame and of the pose file), and so are the tokenizer's weight files. Each shard is
written atomically, then read back (its header, tensor names, shapes and dtype, and the file's
size) before the manifest lists it as complete. A rerun skips a shard listed as complete only while
it still verifies (a truncated or replaced shard is re-encoded) and the fingerprints of its
trajectories and of the tokenizer are unchanged (a stale shard is re-encoded), and training
(`LatentCache.check_compatible`) refuses a cache whose inputs changed since encoding;
`LatentCache` refuses a shard whose size differs from the one recorded.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections import OrderedDict
from pathlib import Path
from typing import Sequence

import torch
from safetensors import SafetensorError, safe_open
from tqdm import tqdm

from drnwm.data.fingerprint import trajectory_fingerprint
from drnwm.utils.fingerprint import files_fingerprint
from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError, DataError, OutputError
from drnwm.utils.io import atomic_save_safetensors, atomic_write_json

MANIFEST = "manifest.json"
_DTYPES = {"float32": torch.float32, "float16": torch.float16, "bfloat16": torch.bfloat16}
_SAFETENSORS_DTYPES = {"float32": "F32", "float16": "F16", "bfloat16": "BF16"}  # names in a shard's header


def cache_key(tokenizer_config: dict, transform: dict, dtype: str = "float32") -> str:
    blob = json.dumps({"tokenizer": tokenizer_config, "transform": transform, "dtype": dtype}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def encode_dataset(
    root,
    tokenizer,
    out: str | os.PathLike | None = None,
    trajectories: Sequence[str] | None = None,
    shard_size: int = 64,
    batch_size: int = 16,
    dtype: str = "float32",
    device: str | torch.device = "cpu",
    dataset=None,
    progress: bool = True,
) -> Path:
    """Encode every frame of `root` (a path or GNMDataset) with `tokenizer.encode(x, sample=False)`.

    Returns the cache folder (default `root/.drnwm-cache/latents-<key>`). Resumable.
    """
    check_encode_options(shard_size, batch_size, dtype)
    ds = dataset or (root if isinstance(root, GNMDataset) else GNMDataset(root))
    tok_cfg, transform = tokenizer.config(), ds.transform_config()
    tok_files = files_fingerprint(tok_cfg.get("path"))
    key = cache_key(tok_cfg, transform, dtype)
    out = Path(out) if out is not None else ds.root / ".drnwm-cache" / f"latents-{key}"
    trajs = sorted(trajectories) if trajectories is not None else ds.trajectories()
    shards = [{"file": f"shard-{i // shard_size:05d}.safetensors", "trajectories": trajs[i: i + shard_size]}
              for i in range(0, len(trajs), shard_size)]
    manifest = {"key": key, "tokenizer": tok_cfg, "tokenizer_files": tok_files, "transform": transform,
                "dtype": dtype, "dataset": str(ds.root), "shards": shards, "complete": [], "shard_bytes": {},
                "inputs": {}}
    mpath = out / MANIFEST
    if mpath.is_file():
        old = _read_manifest(mpath)
        if old.get("key") != key:
            raise DataError(f"{out} holds latents of another tokenizer/transform (key {old.get('key')} != {key}); "
                            "choose another --out or delete it")
        old_inputs = old.get("inputs") if isinstance(old.get("inputs"), dict) else {}
        old_bytes = old.get("shard_bytes") if isinstance(old.get("shard_bytes"), dict) else {}
        if old.get("shards") == shards and old.get("tokenizer_files") == tok_files:
            for shard in shards:  # reuse a complete shard only while it verifies and none of its inputs changed
                if shard["file"] not in old.get("complete", []):
                    continue
                size = _shard_problem(out / shard["file"], shard["trajectories"], key, dtype,
                                      old_bytes.get(shard["file"]))
                if isinstance(size, str):
                    continue
                now = {t: trajectory_fingerprint(ds.root, t) for t in shard["trajectories"]}
                if all(old_inputs.get(t) == fp for t, fp in now.items()):
                    manifest["complete"].append(shard["file"])
                    manifest["shard_bytes"][shard["file"]] = size
                    manifest["inputs"].update(now)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(mpath, manifest)
    todo = [s for s in shards if s["file"] not in manifest["complete"]]
    n_frames = sum(ds.num_frames(t) for s in todo for t in s["trajectories"])
    bar = tqdm(total=n_frames, desc="encoding", unit="frame", disable=not progress)
    for shard in todo:
        tensors, inputs = {}, {}
        for traj in shard["trajectories"]:
            inputs[traj] = trajectory_fingerprint(ds.root, traj)  # before reading: a later change is seen
            T, chunks = ds.num_frames(traj), []
            for start in range(0, T, batch_size):
                idx = list(range(start, min(T, start + batch_size)))
                with torch.no_grad():
                    z = tokenizer.encode(ds.frames(traj, idx).to(device), sample=False)
                chunks.append(z.detach().to("cpu", _DTYPES[dtype]))
                bar.update(len(idx))
            tensors[traj] = torch.cat(chunks)
        try:
            atomic_save_safetensors(out / shard["file"], tensors, metadata={"key": key})
        except OutputError:
            raise
        except OSError as e:  # disk full, a folder in the way: said in one line
            raise OutputError(f"{out / shard['file']}: cannot write the shard ({e.strerror or e})") from None
        # listed as complete only once it reads back whole: a short write must not pass for a shard
        size = _shard_problem(out / shard["file"], shard["trajectories"], key, dtype, shapes={
            t: list(v.shape) for t, v in tensors.items()})
        if isinstance(size, str):
            raise OutputError(f"{out / shard['file']}: the shard just written does not read back ({size}); check "
                              "the disk (full, failing, or a network file system), then rerun `drnwm data encode`")
        manifest["complete"].append(shard["file"])
        manifest["shard_bytes"][shard["file"]] = size
        manifest["inputs"].update(inputs)
        atomic_write_json(mpath, manifest)
    bar.close()
    return out


def _shard_problem(path: Path, trajectories: Sequence[str], key: str, dtype: str, size: int | None = None,
                   shapes: dict[str, list[int]] | None = None) -> int | str:
    """The shard's size in bytes when it is whole, else what is wrong with it: the file's size
    against `size` (recorded when written), its header (safetensors refuses a file its header does
    not exactly cover), the cache key, one tensor per trajectory of dtype `dtype` and rank 4 (and
    of the shapes in `shapes`). Reads the header only."""
    try:
        actual = path.stat().st_size
    except OSError as e:
        return f"cannot stat it ({e.strerror or e})"
    if size is not None and actual != size:
        return f"{actual} bytes, {size} when written"
    try:
        with safe_open(str(path), framework="pt") as f:
            if (f.metadata() or {}).get("key") != key:
                return "written for another cache key"
            if set(f.keys()) != set(trajectories):
                return "its tensors are not the shard's trajectories"
            for t in trajectories:
                sl = f.get_slice(t)
                shape = list(sl.get_shape())
                if len(shape) != 4 or (shapes is not None and shape != shapes[t]):
                    return f"tensor {t!r} has shape {shape}"
                if _SAFETENSORS_DTYPES[dtype] != sl.get_dtype():
                    return f"tensor {t!r} has dtype {sl.get_dtype()}, expected {dtype}"
    except (OSError, SafetensorError) as e:
        return f"unreadable: {e}"
    return actual


def check_encode_options(shard_size: int, batch_size: int, dtype: str) -> None:
    """ConfigError for settings `drnwm data encode` cannot honour (checked before any work)."""
    for name, v in (("--shard-size", shard_size), ("--batch-size", batch_size)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")
    if dtype not in _DTYPES:
        raise ConfigError(f"unknown latent dtype {dtype!r}; choose from {', '.join(_DTYPES)}")


def _read_manifest(path: Path) -> dict:
    try:
        m = json.loads(path.read_text())
        if not isinstance(m, dict) or "shards" not in m:
            raise ValueError("no 'shards'")
        return m
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: unreadable latent-cache manifest ({e})") from e


class LatentCache:
    """Read side: `frames(traj, idx) -> (n, C, h, w)` float32 latents; a small LRU of trajectories."""

    def __init__(self, path: str | os.PathLike, max_cached_trajectories: int = 64):
        self.path = Path(path)
        self.manifest = _read_manifest(self.path / MANIFEST)
        complete = set(self.manifest.get("complete", []))
        missing = [s["file"] for s in self.manifest["shards"] if s["file"] not in complete]
        if missing:
            raise DataError(f"{self.path}: latent cache is incomplete ({len(missing)} shard(s) missing, e.g. "
                            f"{missing[0]}); rerun `drnwm data encode` to finish it")
        sizes = self.manifest.get("shard_bytes") if isinstance(self.manifest.get("shard_bytes"), dict) else {}
        for s in self.manifest["shards"]:  # a stat each: a truncated or replaced shard is named here, not mid-training
            want = sizes.get(s["file"])
            try:
                have = (self.path / s["file"]).stat().st_size
            except OSError as e:
                raise DataError(f"{self.path / s['file']}: latent shard unreadable ({e.strerror or e}); rerun "
                                "`drnwm data encode` to re-encode it") from None
            if want is not None and have != want:
                raise DataError(f"{self.path / s['file']}: latent shard is {have} bytes, {want} when written "
                                "(truncated or replaced); rerun `drnwm data encode` to re-encode it")
        self._where = {t: s["file"] for s in self.manifest["shards"] for t in s["trajectories"]}
        self._lru: OrderedDict[str, torch.Tensor] = OrderedDict()
        self._max = max(1, max_cached_trajectories)

    @property
    def key(self) -> str:
        return self.manifest["key"]

    @property
    def tokenizer_config(self) -> dict:
        return self.manifest["tokenizer"]

    @property
    def transform(self) -> dict:
        return self.manifest["transform"]

    def trajectories(self) -> list[str]:
        return list(self._where)

    def check_compatible(self, dataset, trajectories: Sequence[str] | None = None) -> None:
        """Raise DataError when the cache was made with another image transform than `dataset`'s,
        or when the frames / pose file of a cached trajectory (default: every cached trajectory the
        dataset has), or the tokenizer's weight files, changed since they were encoded."""
        if self.transform != dataset.transform_config():
            raise DataError(f"{self.path}: latents were encoded with transform {self.transform}, "
                            f"but the dataset uses {dataset.transform_config()}")
        inputs = self.manifest.get("inputs")
        if not isinstance(inputs, dict):
            raise DataError(f"{self.path}: this latent cache records no fingerprints of its input frames (written "
                            f"by an older drnwm), so it cannot be checked against {dataset.root}; rerun "
                            "`drnwm data encode` to refresh it")
        tok_files = self.manifest.get("tokenizer_files")
        if tok_files is not None and files_fingerprint(self.tokenizer_config.get("path")) not in (None, tok_files):
            raise DataError(f"{self.path}: the tokenizer's weight files at {self.tokenizer_config.get('path')} "
                            "changed since the latents were encoded; rerun `drnwm data encode`")
        root = Path(dataset.root)
        names = list(trajectories) if trajectories is not None else [t for t in self._where if (root / t).is_dir()]
        stale = [t for t in names if t in self._where and inputs.get(t) != trajectory_fingerprint(root, t)]
        if stale:
            raise DataError(f"{self.path}: the frames or pose file of {len(stale)} trajectory(ies) changed since "
                            f"they were encoded (e.g. {stale[0]!r}{', ' + repr(stale[1]) if len(stale) > 1 else ''}); "
                            f"rerun `drnwm data encode` to re-encode the stale shards")

    def latents(self, traj: str) -> torch.Tensor:
        """(T, C, h, w) latents of a whole trajectory."""
        if traj in self._lru:
            self._lru.move_to_end(traj)
            return self._lru[traj]
        if traj not in self._where:
            raise DataError(f"trajectory {traj!r} is not in the latent cache {self.path}")
        shard = self.path / self._where[traj]
        try:
            with safe_open(str(shard), framework="pt") as f:
                z = f.get_tensor(traj).float()
        except (OSError, SafetensorError) as e:
            raise DataError(f"trajectory {traj!r}: cannot read latents from {shard} ({e})") from e
        self._lru[traj] = z
        if len(self._lru) > self._max:
            self._lru.popitem(last=False)
        return z

    def frames(self, traj: str, idx: Sequence[int] | torch.Tensor) -> torch.Tensor:
        z = self.latents(traj)
        idx = torch.as_tensor(list(idx.tolist() if isinstance(idx, torch.Tensor) else idx), dtype=torch.long)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(z)):
            raise DataError(f"trajectory {traj!r}: frame index out of range 0..{len(z) - 1}: {idx.tolist()}")
        return z[idx]

    def frame(self, traj: str, i: int) -> torch.Tensor:
        return self.frames(traj, [i])[0]
