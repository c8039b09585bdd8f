"""Train / val / test partition of a dataset's trajectories (one rule for every dataset).

The test share is taken first from a seeded permutation, then the validation share from what is
left, so adding a validation split to a dataset keeps its test trajectories unchanged for the same
seed and test fraction. Validation is what every in-training probe and every recipe, checkpoint or
threshold choice reads; test is read by evaluations after the choices are made.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from drnwm.errors import ConfigError

SPLITS = ("train", "val", "test")
DEFAULT_VAL_FRACTION = 0.1


def _count(fraction: float, n: int, available: int) -> int:
    """round(fraction * n), at least one when fraction > 0, keeping one trajectory for training."""
    k = int(round(fraction * n))
    if fraction > 0 and available >= 2:
        k = max(k, 1)
    return max(0, min(k, available - 1))


def partition(names: Sequence[str], order: Sequence[int], test_fraction: float,
              val_fraction: float = DEFAULT_VAL_FRACTION) -> dict[str, list[str]]:
    """{"train", "val", "test"} -> sorted names. `order` is a permutation of range(len(names)):
    test = order[:n_test], val = the next n_val, train = the rest (never empty when names is not:
    validation takes only from what the test split leaves, and never the last training trajectory)."""
    for flag, v in (("--test-fraction", test_fraction), ("--val-fraction", val_fraction)):
        if not 0.0 <= v < 1.0:
            raise ConfigError(f"{flag} must be in [0, 1), got {v}")
    n = len(names)
    n_test = _count(test_fraction, n, n)
    n_val = _count(val_fraction, n, n - n_test)
    pick = lambda idx: sorted(names[i] for i in idx)  # noqa: E731
    return {"test": pick(order[:n_test]), "val": pick(order[n_test:n_test + n_val]),
            "train": pick(order[n_test + n_val:])}


def seeded_order(n: int, seed) -> np.ndarray:
    return np.random.default_rng(seed).permutation(n)
