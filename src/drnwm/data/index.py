"""Test index files in NWM's format: `time.pkl`, `rollout.pkl`, `navigation_eval.pkl`.

What NWM's shipped files hold (read with the restricted unpickler, all five datasets): a pickled
(protocol 4) list of unique tuples `(trajectory: str, current_time: int, min_offset: int,
max_offset: int)` in random order. `current_time` is the index of the current frame (the last of
the 4 context frames) and is always `context_size - 1 + 8 k` (3, 11, 19, ...): candidates are
taken with stride 8 from the first time with a full context. The offsets bound the goal frames
relative to `current_time`:
- time / rollout: `min_offset = max(-64, -current_time)` (goals may lie in the past, down to the
  first frame), `max_offset = 64`, and `current_time + 64 <= T - 1` (the 16 s horizon fits);
- navigation_eval: `min_offset = max_offset = 8`: the goal is the frame 8 ahead (2 s).
`make_index` reproduces this: enumerate every candidate of the split's trajectories, then draw
`n` of them without replacement with `numpy.random.default_rng(seed)`.
"""

from __future__ import annotations

import os
import pickle
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from drnwm.errors import ConfigError, DataError
from drnwm.utils.io import atomic_write_bytes

CONTEXT_SIZE = 4
STRIDE = 8


@dataclass(frozen=True)
class Protocol:
    name: str
    horizon: int  # frames the case must have after current_time
    file_name: str
    default_n: int


PROTOCOLS: dict[str, Protocol] = {
    "time": Protocol("time", 64, "time.pkl", 500),
    "rollout": Protocol("rollout", 64, "rollout.pkl", 150),
    "navigation": Protocol("navigation", 8, "navigation_eval.pkl", 100),
}

Case = tuple[str, int, int, int]


def get_protocol(name: str) -> Protocol:
    key = {"navigation_eval": "navigation"}.get(name, name)
    if key not in PROTOCOLS:
        raise ConfigError(f"unknown protocol {name!r}; one of {', '.join(PROTOCOLS)}")
    return PROTOCOLS[key]


def trajectory_lengths(dataset: str | os.PathLike | Mapping[str, int], split: str | None = "test") -> dict[str, int]:
    """Frames per trajectory of `split` (None: all) of dataset DIR; a mapping is passed through."""
    if isinstance(dataset, Mapping):
        return {str(k): int(v) for k, v in dataset.items()}
    from drnwm.data import safe_pickle
    from drnwm.data.ingest.split import list_trajectories

    root = Path(dataset)
    if split is None:
        names = list_trajectories(root)
    else:
        from drnwm.data.splits import check_split_name, read_traj_names

        split_file = root / "splits" / check_split_name(split) / "traj_names.txt"
        if not split_file.is_file():
            raise DataError(f"{split_file}: missing; run `drnwm data split {root}` first")
        names = read_traj_names(split_file)  # names confined to the root
    lengths = {}
    for name in names:
        data = safe_pickle.load(root / name / "traj_data.pkl")  # safe: restricted unpickler
        try:
            lengths[name] = len(data["position"])
        except (TypeError, KeyError) as e:
            raise DataError(f"{root / name / 'traj_data.pkl'}: no 'position' array") from e
    return lengths


def candidate_cases(lengths: Mapping[str, int], protocol: str, context_size: int = CONTEXT_SIZE,
                    stride: int = STRIDE) -> list[Case]:
    """Every valid case of the protocol, in (sorted trajectory, time) order."""
    proto = get_protocol(protocol)
    cases: list[Case] = []
    for name in sorted(lengths):
        n = lengths[name]
        for t in range(context_size - 1, n - proto.horizon, stride):
            if proto.name == "navigation":
                cases.append((name, t, proto.horizon, proto.horizon))
            else:
                cases.append((name, t, max(-proto.horizon, -t), min(proto.horizon, n - t - 1)))
    return cases


def make_index(dataset: str | os.PathLike | Mapping[str, int], protocol: str, n: int | None = None,
               seed: int = 0, split: str | None = "test", context_size: int = CONTEXT_SIZE,
               stride: int = STRIDE) -> list[Case]:
    """Draw up to `n` (protocol default: 500 / 150 / 100) distinct valid cases with `seed`.

    dataset: DIR (lengths from its trajectories of `split`) or a {trajectory: num_frames} mapping.
    Fewer than `n` cases come back when the split has fewer candidates.
    """
    proto = get_protocol(protocol)
    n = proto.default_n if n is None else int(n)
    if n < 1:
        raise ConfigError(f"--n must be positive, got {n}")
    cands = candidate_cases(trajectory_lengths(dataset, split), proto.name, context_size, stride)
    if not cands:
        raise DataError(f"no trajectory of {dataset} is long enough for the {proto.name} protocol "
                        f"({context_size - 1 + proto.horizon + 1} frames needed)")
    pick = np.random.default_rng(seed).choice(len(cands), size=min(n, len(cands)), replace=False)
    return [cands[int(i)] for i in pick]


def write_index(path: str | os.PathLike, cases: Sequence[Case]) -> None:
    """Pickle (protocol 4, as NWM's files) a list of plain (str, int, int, int) tuples, atomically."""
    rows = [(str(a), int(b), int(c), int(d)) for a, b, c, d in cases]
    atomic_write_bytes(path, pickle.dumps(rows, protocol=4))


def validate_index(dataset: str | os.PathLike | Mapping[str, int], cases: Sequence, protocol: str,
                   context_size: int = CONTEXT_SIZE, split: str | None = None) -> list[str]:
    """Problems (empty list = valid) of `cases` for the protocol's horizon and the 4-frame context."""
    proto = get_protocol(protocol)
    lengths = trajectory_lengths(dataset, split)
    problems = []
    seen = set()
    for i, case in enumerate(cases):
        try:
            traj, t, lo, hi = case
            ok_types = isinstance(traj, str) and all(type(v) is int for v in (t, lo, hi))
        except (TypeError, ValueError):
            problems.append(f"case {i}: not a 4-tuple: {case!r}")
            continue
        if not ok_types:
            problems.append(f"case {i}: types must be (str, int, int, int): {case!r}")
            continue
        if traj not in lengths:
            problems.append(f"case {i}: unknown trajectory {traj!r}")
            continue
        n = lengths[traj]
        if t < context_size - 1:
            problems.append(f"case {i}: current_time {t} leaves no room for {context_size} context frames")
        if t + proto.horizon > n - 1:
            problems.append(f"case {i}: current_time {t} + horizon {proto.horizon} is past the last frame {n - 1}")
        if lo > hi or t + lo < 0 or t + hi > n - 1:
            problems.append(f"case {i}: offsets [{lo}, {hi}] leave the trajectory (0..{n - 1}) from {t}")
        if proto.name == "navigation" and not (lo == hi == proto.horizon):
            problems.append(f"case {i}: navigation goals are {proto.horizon} ahead, got [{lo}, {hi}]")
        if proto.name != "navigation" and hi < proto.horizon:
            problems.append(f"case {i}: max_offset {hi} below the horizon {proto.horizon}")
        if tuple(case) in seen:
            problems.append(f"case {i}: duplicate {case!r}")
        seen.add(tuple(case))
    return problems


def default_index_path(root: str | os.PathLike, protocol: str, split: str = "test") -> Path:
    return Path(root) / "splits" / split / get_protocol(protocol).file_name
