"""On-disk mask cache for every training triplet of a dataset.

Triplet for chunk start c (= last context frame p): goals g = c+1..c+K, future f = c+K+1; c runs
over N-1 .. T-K-2 of every train trajectory. Layout:

    CACHE/<key>/config.json            the settings that produced the masks (key = their hash):
        mask config, source, matcher (and a fingerprint of its weight file), image transform,
        camera, chunk K, stride, context
    CACHE/<key>/<traj>.safetensors     one atomic shard per trajectory:
        index (n, 2) int64 [c, g]; reliability (n,) float32; gated (n,) uint8;
        M_past, M_fut (n, ceil(L*L/8)) uint8 = numpy.packbits of the row-major L x L bool masks
        metadata: traj, L, inputs (drnwm.data.fingerprint of the trajectory's frames and poses)

A trajectory whose shard exists with the fingerprint of its current frames and poses is skipped,
so an interrupted build resumes where it stopped; a stale shard is rebuilt. Training checks the
chunk, stride, context and grid against its config and refuses shards whose inputs changed
(`MaskCache.check_compatible`).
"""

from __future__ import annotations

import json
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import numpy as np
import torch
from safetensors import SafetensorError, safe_open
from safetensors.numpy import load_file
from tqdm import tqdm

from drnwm.data.fingerprint import trajectory_fingerprint
from drnwm.utils.fingerprint import files_fingerprint
from drnwm.data.gnm import GNMDataset
from drnwm.errors import ConfigError, DataError
from drnwm.masks.epipolar import MaskConfig, build_triplet_masks
from drnwm.matching import build_matcher
from drnwm.utils.io import atomic_save_safetensors, atomic_write_json

CONTEXT_SIZE = 4
STRIDE = 1  # goals c+1..c+K, future c+K+1 (ChunkSamples with strides (1,))
FORMAT = 2  # config.json / shard metadata with input fingerprints, chunk and stride
SOURCES = ("matches", "poses")
MATCHERS = ("sift", "loftr")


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


def cache_key(cfg: MaskConfig, source: str, matcher_spec: dict, image_size: int, **settings) -> str:
    """Hash of everything that changes a mask but the data (chunk, stride, transform, camera, ...
    go in `settings`); the data is fingerprinted per shard."""
    return cfg.key(source=source, matcher=matcher_spec, image_size=image_size, **settings)


def _shard_inputs(path: Path) -> str | None:
    """The input fingerprint stored in a shard's metadata (None: unreadable or none recorded)."""
    try:
        with safe_open(str(path), framework="np") as f:
            return (f.metadata() or {}).get("inputs")
    except (OSError, SafetensorError, ValueError):
        return None


def check_build_options(source: str, matcher_spec: dict, chunk: int, workers: int) -> None:
    """ConfigError for settings `drnwm masks build` cannot honour (checked before any work)."""
    if source not in SOURCES:
        raise ConfigError(f"--source must be one of {', '.join(SOURCES)}, got {source!r}")
    if not isinstance(matcher_spec, dict) or matcher_spec.get("name") not in MATCHERS:
        raise ConfigError(f"--matcher must be one of {', '.join(MATCHERS)}, got {matcher_spec!r}")
    if matcher_spec["name"] == "loftr" and not (matcher_spec.get("weights_path") not in (None, "None")
                                                and Path(matcher_spec["weights_path"]).is_file()):
        raise ConfigError(f"--matcher loftr needs --loftr-weights FILE (a local LoFTR state dict), got "
                          f"{matcher_spec.get('weights_path')!r}")
    up = matcher_spec.get("upscale", 1.0)
    if isinstance(up, bool) or not isinstance(up, (int, float)) or not 0 < up <= 16:
        raise ConfigError(f"--sift-upscale must be a number in (0, 16], got {up!r}")
    for name, v in (("--chunk", chunk), ("--workers", workers)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ConfigError(f"{name} must be an integer >= 1, got {v!r}")


def _build_traj(data: str, traj: str, cfg_dict: dict, source: str, matcher_spec: dict, chunk: int,
                out_file: str, image_size: int | None) -> tuple[str, int]:
    """Worker: every triplet of one trajectory -> one shard. Returns (traj, number of masks)."""
    torch.set_num_threads(1)
    cfg = MaskConfig.from_dict(cfg_dict)
    ds = GNMDataset(data, image_size=image_size)
    inputs = trajectory_fingerprint(ds.root, traj)  # before reading: a later change is seen as stale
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
    atomic_save_safetensors(out_file, tensors, metadata={"traj": traj, "L": str(L), "inputs": inputs,
                                                         "chunk": str(chunk), "stride": str(STRIDE)})
    return traj, len(index)


def build_cache(data: str | os.PathLike, out: str | os.PathLike | None = None, source: str = "matches",
                matcher_spec: dict | None = None, cfg: MaskConfig | None = None, chunk: int = 3,
                workers: int = 2, split: str = "train", progress: bool = True) -> Path:
    """Precompute the masks of every training triplet; returns the keyed cache folder."""
    cfg = cfg or MaskConfig()
    matcher_spec = matcher_spec or {"name": "sift"}
    check_build_options(source, matcher_spec, chunk, workers)
    ds = GNMDataset(data, image_size=cfg.image_size[0])
    if ds.camera is None and source == "poses":
        raise DataError(f"{data}: source 'poses' needs camera intrinsics (camera.json or the dataset config)")
    trajs = ds.trajectories(split)
    settings = {"chunk": chunk, "stride": STRIDE, "context": CONTEXT_SIZE, "transform": ds.transform_config(),
                "camera": ds.camera.to_dict() if ds.camera is not None else None,
                "matcher_files": files_fingerprint(matcher_spec.get("weights_path"))}
    key = cache_key(cfg, source, matcher_spec, ds.image_size, **settings)
    folder = Path(out or Path(data) / "mask_cache") / key
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_json(folder / "config.json", {"key": key, "format": FORMAT, "mask_config": cfg.to_dict(),
                                               "source": source, "matcher": matcher_spec, "image_size": ds.image_size,
                                               **settings, "data": str(data)})
    # a shard is reused only while it records the fingerprint of its trajectory's current inputs
    todo = [t for t in trajs if not (folder / shard_name(t)).is_file()
            or _shard_inputs(folder / shard_name(t)) != trajectory_fingerprint(ds.root, t)]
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
        try:
            self.config = json.loads(cfg_file.read_text())
            self.mask_config = MaskConfig.from_dict(self.config["mask_config"])
        except (OSError, ValueError, KeyError, TypeError, ConfigError) as e:
            raise DataError(f"{cfg_file}: unreadable mask-cache config ({type(e).__name__}: {e})") from None
        self.L = self.mask_config.num_tokens
        self._shards: dict[str, dict] = {}

    def check_compatible(self, dataset, *, chunk_size: int, strides=(STRIDE,), context_size: int | None = None,
                         split: str | None = "train", trajectories=None) -> None:
        """Refuse a cache built for other chunks (ConfigError: chunk K, stride, context) or whose
        shards are missing or stale for the trajectories training will read (DataError naming them:
        their frames or poses changed since the masks were built)."""
        c = self.config
        if c.get("format") != FORMAT or "chunk" not in c:
            raise DataError(f"mask cache {self.path} records neither its chunk size nor its input fingerprints "
                            "(written by an older drnwm): rebuild it with `drnwm masks build`")
        if int(c["chunk"]) != int(chunk_size):
            raise ConfigError(f"masks.cache {self.path} was built for chunks of K = {c['chunk']} goals, the recipe "
                              f"uses recipe.chunk_size = {chunk_size}: rebuild it with `drnwm masks build --chunk "
                              f"{chunk_size}`")
        if tuple(int(s) for s in strides) != (int(c.get("stride", STRIDE)),):
            raise ConfigError(f"masks.cache {self.path} holds stride-{c.get('stride', STRIDE)} chunks, the recipe "
                              f"samples strides {list(strides)}")
        if context_size is not None and int(context_size) < int(c.get("context", CONTEXT_SIZE)):
            raise ConfigError(f"masks.cache {self.path} holds chunks from frame {int(c['context']) - 1} on (context "
                              f"{c['context']}), data.context_size = {context_size} needs earlier ones")
        if self.config.get("transform") not in (None, dataset.transform_config()):
            raise ConfigError(f"masks.cache {self.path} was built with image transform {c['transform']}, the dataset "
                              f"uses {dataset.transform_config()}")
        names = list(trajectories) if trajectories is not None else dataset.trajectories(split)
        missing = [t for t in names if not (self.path / shard_name(t)).is_file()]
        if missing:
            raise DataError(f"mask cache {self.path}: no shard for {len(missing)} trajectory(ies) (e.g. {missing[0]!r}); "
                            "run `drnwm masks build` for this split")
        stale = [t for t in names if _shard_inputs(self.path / shard_name(t)) != trajectory_fingerprint(dataset.root, t)]
        if stale:
            raise DataError(f"mask cache {self.path}: the frames or poses of {len(stale)} trajectory(ies) changed since "
                            f"their masks were built (e.g. {stale[0]!r}{', ' + repr(stale[1]) if len(stale) > 1 else ''});"
                            " rerun `drnwm masks build` to rebuild the stale shards")

    def _shard(self, traj: str) -> dict:
        if traj not in self._shards:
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
        n = 0
        for f in self.path.glob("*.safetensors"):
            with safe_open(str(f), "np") as h:
                n += h.get_slice("index").get_shape()[0]
        return n
