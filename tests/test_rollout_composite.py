"""`AnchorSplitWorldModel`: anchors from one world model, chunk frames from another."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from drnwm.errors import ConfigError
from drnwm.rollout.api import RolloutCase, WorldModel
from drnwm.rollout.composite import AnchorSplitWorldModel
from drnwm.rollout.rollout import build_schedule, rollout_batch


class _Constant(WorldModel):
    """Every predicted frame is `value`; records what it was asked for."""

    def __init__(self, value, supports_future=False, size=(8, 8), max_batch=None):
        self.value, self.supports_future, self.image_size, self.max_batch = value, supports_future, size, max_batch
        self.notes = [f"constant {value}"]
        self.asked = []

    def generate(self, requests, generator=None):
        self.asked += [(r.future is not None, int(r.rel_t.max())) for r in requests]
        return [torch.full((r.num_targets, 3, *self.image_size), float(self.value)) for r in requests]


def _case(horizon=8):
    poses = torch.zeros(horizon, 3)
    poses[:, 0] = torch.arange(1, horizon + 1) * 0.1
    return RolloutCase(context=torch.zeros(4, 3, 8, 8), context_poses=torch.zeros(4, 3), future_poses=poses)


def test_anchors_and_chunks_go_to_their_own_models():
    anchors, chunks = _Constant(1.0), _Constant(-1.0, supports_future=True, max_batch=5)
    wm = AnchorSplitWorldModel(anchors, chunks, anchor_name="A", chunk_name="C")
    assert wm.supports_future and wm.max_batch == 5 and "A: constant 1.0" in wm.notes
    res = rollout_batch(wm, [_case(), _case()], build_schedule("anchor", 8, 4, interval=4))[0]
    got = {i: float(res.frame(i).mean()) for i in res.indices}
    assert got == {1: -1.0, 2: -1.0, 3: -1.0, 4: 1.0, 5: -1.0, 6: -1.0, 7: -1.0, 8: 1.0}
    assert anchors.asked and not any(f for f, _ in anchors.asked)  # no chunk request reached the anchor model
    assert chunks.asked and all(f for f, _ in chunks.asked)
    # an AR rollout has no future anchors: every frame is the anchor model's
    res = rollout_batch(wm, [_case()], build_schedule("ar", 8, 4))[0]
    assert float(res.frames.min()) == 1.0


def test_frame_sizes_must_agree():
    with pytest.raises(ConfigError, match="same size"):
        AnchorSplitWorldModel(_Constant(1.0, size=(8, 8)), _Constant(0.0, size=(16, 16)))


def test_eval_anchor_checkpoint_takes_the_anchors_from_another_model(tmp_path):
    """End to end through `drnwm eval`: the oracle filling chunks with copy-last's anchors scores the
    anchor horizon (1 s = frame 4 = an anchor at interval 4) exactly as the copy-last row does."""
    from typer.testing import CliRunner

    from drnwm.cli import build_app
    from drnwm.synthetic import generate_dataset

    root = tmp_path / "data"
    generate_dataset(root, trajectories=3, frames=72, size=32, seed=0, test_fraction=0.67, progress=False)
    common = ["eval", "--checkpoint", "oracle", "--data", str(root), "--seeds", "0", "--horizons", "1,0.75",
              "--no-fid", "--no-geometric", "--no-flow", "--cases", "2", "--mode", "anchor", "--interval", "4"]
    res = CliRunner().invoke(build_app(), common + ["--out", str(tmp_path / "split"), "--anchor-checkpoint", "copy-last",
                                                    "--save-frames"])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "split" / "results.json").read_text())
    sec = data["protocols"]["rollout"]
    psnr = sec["per_case"]["1"]["psnr"]
    assert psnr == sec["references"]["copy_last"]["per_case"]["1"]["psnr"]
    # the chunk frame before it (0.75 s = frame 3) is still the oracle's
    assert sec["per_case"]["0.75"]["psnr"] == sec["references"]["oracle"]["per_case"]["0.75"]["psnr"]
    assert data["config"]["anchor_checkpoint"] == "copy-last"
    assert data["name"] == "oracle (anchor, anchors from copy-last)"
    # --save-frames: the frames scored, loadable without pickle; the anchor frame is the last observation
    saved = np.load(tmp_path / "split" / "frames_rollout.npz", allow_pickle=False)
    assert saved["pred"].shape == (1, 2, 2, 32, 32, 3) and saved["pred"].dtype == np.uint8
    assert saved["gt"].shape == (2, 2, 32, 32, 3) and list(saved["horizons"]) == [1.0, 0.75]
    assert (saved["pred"][0, :, 0] == saved["obs"]).all() and not (saved["pred"][0, :, 1] == saved["obs"]).all()
    assert any(n.startswith("anchors (requests without a future anchor) from copy-last") for n in data["notes"])


def test_names_option_is_parsed_once_for_every_compare_command():
    from drnwm.rollout.factory import parse_names

    assert parse_names(None, 3) is None
    assert parse_names("NWM AR, DR-NWM ,", 2) == ["NWM AR", "DR-NWM"]
    with pytest.raises(ConfigError, match="2 names for 3 runs"):
        parse_names("a,b", 3)
