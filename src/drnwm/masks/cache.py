"""On-disk mask cache for every training triplet of a dataset.

Triplet for chunk start c (= last context frame p): goals g = c+1..c+K, future f = c+K+1; c runs
over N-1 .. T-K-2 of every train trajectory. Layout:

    CACHE/<key>/config.json            the settings that produced the masks (key = their hash)
    CACHE/<key>/<traj>.safetensors     one atomic shard per trajectory:
        index (n, 2) int64 [c, g]; reliability (n,) float32; gated (n,) uint8;
        M_past, M_fut (n, ceil(L*L/8)) uint8 = numpy.packbits of the row-major L x L bool masks

A trajectory whose shard exists is skipped, so an interrupted build resumes where it stopped.
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import torch

from drnwm.errors import DataError
from drnwm.masks.epipolar import MaskConfig, build_triplet_masks
from drnwm.utils.io import atomic_save_safetensors, atomic_write_json

CONTEXT_SIZE = 4


def shard_name(traj: str) -> str:
    return traj.replace(os.sep, "__").replace("/", "__") + ".safetensors"


def triplets(num_frames: int, chunk: int = 3, context: int = CONTEXT_SIZE) -> list[tuple[int, int, int]]:
    """(p = c, g, f = c + K + 1) for every valid chunk start c of a trajectory of `num_frames`."""
    return [(c, g, c + chunk + 1) for c in range(context - 1, num_frames - chunk - 1)
            for g in range(c + 1, c + chunk + 1)]


def pack(masks: torch.Tensor) -> np.ndarray:
    """(n, L, L) bool -> (n, ceil(L*L/8)) uint8."""
    return np.packbits(masks.reshape(len(masks), -1).numpy().astype(np.uint8), axis=1)


def unpack(packed: np.ndarray, L: int) -> torch.Tensor:
    """(n, B) uint8 -> (n, L, L) bool."""
    bits = np.unpackbits(packed, axis=1, count=L * L)
    return torch.from_numpy(bits.astype(bool)).reshape(len(packed), L, L)


def cache_key(cfg: MaskConfig, source: str, matcher_spec: dict, image_size: int) -> str:
    return cfg.key(source=source, matcher=matcher_spec, image_size=image_size)


def _build_traj(data: str, traj: str, cfg_dict: dict, source: str, matcher_spec: dict, chunk: int,
                out_file: str, image_size: int | None) -> tuple[str, int]:
    """Worker: every triplet of one trajectory -> one shard. Returns (traj, number of masks)."""
    torch.set_num_threads(1)
    from drnwm.data.gnm import GNMDataset
    from drnwm.matching import build_matcher

    cfg = MaskConfig.from_dict(cfg_dict)
    ds = GNMDataset(data, image_size=image_size)
    matcher = build_matcher(matcher_spec)
    camera = ds.camera
    poses = ds.poses(traj)
    trips = triplets(ds.num_frames(traj), chunk)
    frames: dict[int, torch.Tensor] = {}

    def frame(i):
        if i not in frames:
            frames[i] = ds.frame(traj, i)
        return frames[i]

    index, rel, gated, mp, mf = [], [], [], [], []
    pf_cache: dict[tuple[int, int], tuple] = {}
    for p, g, f in trips:
        if (p, f) not in pf_cache:  # the p-f matches are shared by the K goals of a chunk
            pf_cache = {(p, f): matcher.match(frame(p), frame(f))[:2]}
        t = build_triplet_masks(frame(p), frame(g) if source == "matches" else None, frame(f), source=source,
                                matcher=matcher, camera=camera, pose_p=poses[p], pose_g=poses[g], pose_f=poses[f],
                                cfg=cfg, pf_matches=pf_cache[(p, f)])
        index.append((p, g)), rel.append(t.reliability), gated.append(t.gated)
        mp.append(t.M_past), mf.append(t.M_fut)
    L = cfg.num_tokens
    empty = torch.zeros(0, L, L, dtype=torch.bool)
    tensors = {
        "index": torch.tensor(index, dtype=torch.int64).reshape(-1, 2),
        "reliability": torch.tensor(rel, dtype=torch.float32),
        "gated": torch.tensor(gated, dtype=torch.uint8),
        "M_past": torch.from_numpy(pack(torch.stack(mp) if mp else empty)),
        "M_fut": torch.from_numpy(pack(torch.stack(mf) if mf else empty)),
    }
    atomic_save_safetensors(out_file, tensors, metadata={"traj": traj, "L": str(L)})
    return traj, len(index)


def build_cache(data: str | os.PathLike, out: str | os.PathLike | None = None, source: str = "matches",
                matcher_spec: dict | None = None, cfg: MaskConfig | None = None, chunk: int = 3,
                workers: int = 2, split: str = "train", progress: bool = True) -> Path:
    """Precompute the masks of every training triplet; returns the keyed cache folder."""
    from tqdm import tqdm

    from drnwm.data.gnm import GNMDataset

    cfg = cfg or MaskConfig()
    matcher_spec = matcher_spec or {"name": "sift"}
    ds = GNMDataset(data, image_size=cfg.image_size[0])
    if ds.camera is None and source == "poses":
        raise DataError(f"{data}: source 'poses' needs camera intrinsics (camera.json or the dataset config)")
    trajs = ds.trajectories(split)
    key = cache_key(cfg, source, matcher_spec, ds.image_size)
    folder = Path(out or Path(data) / "mask_cache") / key
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / "config.json", {"key": key, "mask_config": cfg.to_dict(), "source": source,
                                               "matcher": matcher_spec, "image_size": ds.image_size,
                                               "chunk": chunk, "context": CONTEXT_SIZE, "data": str(data)})
    todo = [t for t in trajs if not (folder / shard_name(t)).is_file()]
    args = [(str(data), t, cfg.to_dict(), source, matcher_spec, chunk, str(folder / shard_name(t)),
             ds.image_size) for t in todo]
    bar = tqdm(total=len(trajs), initial=len(trajs) - len(todo), desc="masks", unit="traj", disable=not progress)
    if workers <= 1:
        for a in args:
            _build_traj(*a)
            bar.update()
    else:
        with ProcessPoolExecutor(max_workers=workers) as pool:
            for fut in as_completed([pool.submit(_build_traj, *a) for a in args]):
                fut.result()
                bar.update()
    bar.close()
    return folder


class MaskCache:
    """Reader: `cache.get(traj, c, g) -> (M_past (L, L), M_fut (L, L), reliability float)`.

    `path` is the keyed folder (the one `build_cache` returns, holding config.json).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        cfg_file = self.path / "config.json"
        if not cfg_file.is_file():
            raise DataError(f"{self.path}: not a mask cache (no config.json); run `drnwm masks build`")
        self.config = json.loads(cfg_file.read_text())
        self.mask_config = MaskConfig.from_dict(self.config["mask_config"])
        self.L = self.mask_config.num_tokens
        self._shards: dict[str, dict] = {}

    def _shard(self, traj: str) -> dict:
        if traj not in self._shards:
            from safetensors.numpy import load_file

            f = self.path / shard_name(traj)
            if not f.is_file():
                raise DataError(f"mask cache {self.path}: no shard for trajectory {traj!r}")
            d = load_file(str(f))
            lookup = {(int(c), int(g)): i for i, (c, g) in enumerate(d["index"])}
            self._shards[traj] = {**d, "lookup": lookup}
        return self._shards[traj]

    def get(self, traj: str, c: int, g: int) -> tuple[torch.Tensor, torch.Tensor, float]:
        s = self._shard(traj)
        i = s["lookup"].get((int(c), int(g)))
        if i is None:
            raise DataError(f"mask cache {self.path}: no triplet (c={c}, g={g}) in trajectory {traj!r}")
        M_past = unpack(s["M_past"][i:i + 1], self.L)[0]
        M_fut = unpack(s["M_fut"][i:i + 1], self.L)[0]
        return M_past, M_fut, float(s["reliability"][i])

    def __contains__(self, item) -> bool:
        traj, c, g = item
        try:
            return (int(c), int(g)) in self._shard(traj)["lookup"]
        except DataError:
            return False

    def __len__(self) -> int:
        from safetensors import safe_open

        n = 0
        for f in self.path.glob("*.safetensors"):
            with safe_open(str(f), "np") as h:
                n += h.get_slice("index").get_shape()[0]
        return n
