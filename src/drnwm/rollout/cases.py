"""Rollout cases from a dataset: NWM's `splits/test/rollout.pkl` when present, else windows over
the split's trajectories (a split with neither is a DataError naming the splits that exist).

A case at (traj, t) has observations at frames t-N+1..t (indices -N+1..0) and commanded poses /
ground-truth frames t+1..t+horizon (the recorded trajectory). Index rows whose trajectory is too
short for the horizon are skipped (NWM's index was built for its own horizons); rows naming a
trajectory the dataset lacks are skipped with a warning (a partial copy of a benchmark), or are an
error when none is left; a row that is malformed for its own trajectory (time or offsets outside
its frames) is an error (`drnwm.data.layout.validate_index`): a wrong index must not evaluate
other frames silently.
"""

from __future__ import annotations

import warnings
from pathlib import Path

from drnwm.data.layout import check_split_name, load_index, validate_index
from drnwm.errors import DataError
from drnwm.rollout.api import RolloutCase


def index_rows(dataset, horizon: int, num_context: int = 4, split: str = "test", index: str = "rollout",
               max_cases: int | None = None) -> list[tuple[str, int]]:
    """(traj, time) of usable cases, in the order of the index (or of the fallback windows)."""
    check_split_name(split)  # `--split ../x` must not read outside the dataset's splits
    candidates = [dataset.root / "splits" / split / f"{index}.pkl"]
    if getattr(dataset, "splits_dir", None) is not None:
        candidates.insert(0, Path(dataset.splits_dir) / split / f"{index}.pkl")
    rows: list[tuple[str, int]] = []
    path = next((p for p in candidates if p.is_file()), None)
    if path is not None:
        entries = load_index(path)
        present, missing = [], []
        for row in entries:  # a missing folder is "not in this copy"; a broken one still raises below
            (present if (Path(dataset.root) / row[0]).is_dir() else missing).append(row)
        missing = [row[0] for row in missing]
        if entries and not present:
            raise DataError(f"{path}: none of its {len(entries)} rows names a trajectory of {dataset.root} "
                            f"(e.g. {missing[0]!r}): is it the index of another dataset?")
        if missing:
            warnings.warn(f"{path}: {len(missing)} of {len(entries)} rows name trajectories that "
                          f"{dataset.root} lacks (e.g. {missing[0]!r}); they are skipped", stacklevel=2)
        validate_index(present, dataset, source=str(path))
        for traj, t, _lo, _hi in present:
            if t - num_context + 1 >= 0 and t + horizon < dataset.num_frames(traj):
                rows.append((traj, t))
    else:
        trajs = dataset.trajectories(split)  # a missing split is an error, never "every trajectory"
        window = num_context + horizon
        for traj in trajs:
            n = dataset.num_frames(traj)
            for start in range(0, n - window + 1, window):
                rows.append((traj, start + num_context - 1))
    if max_cases is not None:
        rows = rows[:max_cases]
    return rows


def load_case(dataset, traj: str, t: int, horizon: int, num_context: int = 4, case_id: int = 0,
              with_gt: bool = True) -> RolloutCase:
    poses = dataset.poses(traj)
    n = dataset.num_frames(traj)
    if t - num_context + 1 < 0 or t + horizon >= n:
        raise DataError(f"trajectory {traj!r} ({n} frames) cannot hold a case at t={t} with horizon {horizon}")
    ctx_idx = list(range(t - num_context + 1, t + 1))
    fut_idx = list(range(t + 1, t + horizon + 1))
    return RolloutCase(
        context=dataset.frames(traj, ctx_idx), context_poses=poses[ctx_idx].clone(),
        future_poses=poses[fut_idx].clone(), gt_frames=dataset.frames(traj, fut_idx) if with_gt else None,
        traj=traj, time=t, case_id=case_id,
    )


def load_cases(dataset, horizon: int, case_ids: list[int] | None = None, num_context: int = 4, split: str = "test",
               index: str = "rollout", with_gt: bool = True, limit: int | None = None) -> list[RolloutCase]:
    """Cases by position in the usable index (case_ids None = all of them, or the first `limit`)."""
    rows = index_rows(dataset, horizon, num_context, split, index)
    if not rows:
        raise DataError(f"{dataset.root}: no {split} case can hold a horizon of {horizon} frames")
    ids = list(range(len(rows) if limit is None else min(limit, len(rows)))) if case_ids is None else case_ids
    for i in ids:
        if not 0 <= i < len(rows):
            raise DataError(f"case {i} out of range: {len(rows)} usable {split} cases for horizon {horizon}")
    return [load_case(dataset, *rows[i], horizon, num_context, case_id=i, with_gt=with_gt) for i in ids]
