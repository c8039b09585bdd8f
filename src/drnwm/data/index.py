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
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from drnwm.data.layout import (POSE_FILE, index_problems, list_trajectories, read_poses, read_traj_names,
                               split_file, write_index)  # noqa: F401  (write_index: this module's writers' name)
from drnwm.errors import ConfigError, DataError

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
    root = Path(dataset)
    if split is None:
        names = list_trajectories(root)
    else:
        names_file = split_file(root, split)
        if not names_file.is_file():
            raise DataError(f"{names_file}: missing; run `drnwm data split {root}` first")
        names = read_traj_names(names_file)  # names confined to the root
    return {name: len(read_poses(root / name / POSE_FILE)) for name in names}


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


def protocol_problems(dataset: str | os.PathLike | Mapping[str, int], cases: Sequence, protocol: str,
                      context_size: int = CONTEXT_SIZE, split: str | None = None) -> list[str]:
    """Problems (empty list = valid) of `cases` for the protocol (its horizon, the 4-frame context,
    plain ints, no duplicates), by `drnwm.data.layout.index_problems`."""
    proto = get_protocol(protocol)
    return index_problems(cases, trajectory_lengths(dataset, split), horizon=proto.horizon, context_size=context_size,
                          fixed_offset=proto.horizon if proto.name == "navigation" else None)


def default_index_path(root: str | os.PathLike, protocol: str, split: str = "test") -> Path:
    return split_file(root, split).parent / get_protocol(protocol).file_name
