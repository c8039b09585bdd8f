"""The package's one [-1, 1] <-> uint8 conversion (drnwm.utils.images): exact round trip, range,
dtypes, layouts."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from drnwm.errors import ConfigError
from drnwm.utils.images import from_uint8, from_uint8_tensor, to_uint8, to_uint8_tensor


def test_every_uint8_value_survives_the_round_trip():
    levels = torch.arange(256, dtype=torch.uint8)
    images = from_uint8_tensor(levels)
    assert images.dtype == torch.float32
    assert images[0] == -1.0 and images[-1] == 1.0 and bool((images.diff() > 0).all())
    assert torch.equal(to_uint8_tensor(images), levels)


def test_numpy_frames_move_their_channels_and_come_back_unchanged():
    frames = np.random.default_rng(0).integers(0, 256, (2, 5, 7, 3), dtype=np.uint8)  # (N, H, W, 3)
    images = from_uint8(frames)
    assert images.shape == (2, 3, 5, 7) and images.dtype == torch.float32 and images.is_contiguous()
    assert float(images.min()) >= -1.0 and float(images.max()) <= 1.0
    back = to_uint8(images)
    assert back.dtype == np.uint8 and back.shape == frames.shape
    np.testing.assert_array_equal(back, frames)
    images[0] = 0.0  # a copy: the caller's frames are untouched
    np.testing.assert_array_equal(to_uint8(from_uint8(frames)), frames)


def test_out_of_range_values_clamp_and_levels_round_to_nearest():
    x = torch.tensor([-3.0, -1.0, 0.0, 1.0, 7.0])
    assert to_uint8_tensor(x).tolist() == [0, 0, 128, 255, 255]  # 0 -> 127.5 -> 128
    levels = from_uint8_tensor(torch.tensor([10, 200], dtype=torch.uint8))
    nudged = torch.stack([levels + 0.49 / 127.5, levels - 0.49 / 127.5])
    assert to_uint8_tensor(nudged).tolist() == [[10, 200], [10, 200]]


def test_layout_and_device_are_kept_by_the_tensor_pair():
    x = torch.rand(4, 3, 2, 2) * 2 - 1
    u = to_uint8_tensor(x)
    assert u.shape == x.shape and u.dtype == torch.uint8 and u.device == x.device
    assert (from_uint8_tensor(u) - x).abs().max() <= 1 / 255 + 1e-6  # half a level, in [-1, 1] units


def test_wrong_inputs_are_refused():
    with pytest.raises(ConfigError, match="uint8"):
        from_uint8_tensor(torch.zeros(3, 2, 2))
    with pytest.raises(ConfigError, match="uint8"):
        from_uint8(np.zeros((2, 2, 3), np.float32))
    with pytest.raises(ConfigError, match=r"\(\.\.\., H, W, 3\)"):
        from_uint8(np.zeros((3, 4, 4), np.uint8))
