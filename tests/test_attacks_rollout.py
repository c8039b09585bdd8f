"""Hostile inputs to rollouts (the Python API, `drnwm rollout`, ModelWorldModel): each is a clear
one-line error of the package, or a correct and documented result, never black or unlabelled frames.

- non-finite or overflowing actions, poses, weights and model outputs;
- an anchor rollout whose chunks are longer than the AC-DiT's training chunks;
- `rollout(step=s)`, which predicts every s-th frame only;
- transposed `poses=`.
"""

from __future__ import annotations

import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import drnwm
from drnwm.errors import CheckpointError, ConfigError, DrnwmError

models = pytest.importorskip("drnwm.models")
synthetic = pytest.importorskip("drnwm.synthetic")

from drnwm.cli import build_app  # noqa: E402
from drnwm.data.gnm import GNMDataset  # noqa: E402
from drnwm.rollout.api import GenerationRequest  # noqa: E402
from drnwm.rollout.model import ModelWorldModel  # noqa: E402

SIZE = 8
SHIPPED = Path(__file__).resolve().parents[1] / "src" / "drnwm" / "assets" / "checkpoints"


def _save(out: Path, arch: str = "cdit", chunk_size: int = 3, spacing: float = 0.25, extra: dict | None = None,
          final_scale: float | None = None, in_channels: int = 3, input_size: int = SIZE,
          tokenizer: dict | None = None, image_size: int = SIZE) -> Path:
    """A tiny random-weight CDiT / AC-DiT folder (pixel tokenizer unless `tokenizer`)."""
    cfg = models.cdit_config("CDiT-micro", input_size=input_size, in_channels=in_channels)
    model = models.CDiT(cfg) if arch == "cdit" else models.ACDiT(models.ACDiTConfig(cdit=cfg, chunk_size=chunk_size))
    torch.manual_seed(0)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0, 0.02)
        if final_scale is not None:  # finite weights whose outputs overflow float32
            for name, p in model.named_parameters():
                if name.startswith("final_layer") and p.ndim == 2:
                    p.mul_(final_scale)
    models.save_pretrained(model, out, extra_config={
        "tokenizer": tokenizer or {"name": "pixel", "space_to_depth": 1}, "image_size": image_size,
        "metric_waypoint_spacing": spacing, **(extra or {})})
    return out


def _ctx(n: int = 4) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, SIZE, SIZE, 3), dtype=np.uint8)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("world")
    synthetic.generate_dataset(root, trajectories=3, frames=24, size=SIZE, seed=0, test_fraction=0.34,
                               progress=False)
    return root


def _cli(args):
    return CliRunner().invoke(build_app(), [str(a) for a in args])


def _one_line_error(res, *needles):
    """The command failed with a DrnwmError (`drnwm` prints it as one line, exit 2), naming `needles`."""
    assert res.exit_code != 0, res.output
    assert isinstance(res.exception, DrnwmError), repr(res.exception)  # not a traceback of another type
    msg = str(res.exception)
    assert "\n" not in msg
    for n in needles:
        assert n in msg, (n, msg)


# --- M: NaN / inf actions, overflowing weights and outputs ------------------------------------

def test_nonfinite_and_overflowing_actions_are_refused_at_api_entry(tmp_path):
    wm = drnwm.load(_save(tmp_path / "c"), steps=2)
    ctx = _ctx()
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="NaN/inf"):
            wm.rollout(ctx, [[0.1, 0.0, 0.0], [bad, 0.0, 0.0]])
        with pytest.raises(ConfigError, match="NaN/inf"):
            wm.predict(ctx, (0.1, bad, 0.0))
    # finite, but inf once it is the model's float32 action
    with pytest.raises(ConfigError, match="float32"):
        wm.rollout(ctx, [[1e39, 0.0, 0.0]] * 2, units="metric")
    with pytest.raises(ConfigError, match="NaN/inf"):
        wm.rollout(ctx, [[0.1, 0.0, 0.0]] * 2, poses=np.full((4, 3), np.nan))
    with pytest.raises(ConfigError, match="NaN/inf"):  # float frames with NaN pass the [-1, 1] range check
        wm.predict(torch.full((4, 3, SIZE, SIZE), float("nan")), (0.1, 0.0, 0.0))
    with pytest.raises(ConfigError, match="NaN/inf"):  # every world model, not only checkpoints
        drnwm.load("copy-last").rollout(ctx, [[float("nan"), 0.0, 0.0]])
    # below the API: a request with NaN motion handed to the model directly
    req = GenerationRequest(context=torch.zeros(4, 3, SIZE, SIZE), rel_poses=torch.full((1, 3), float("nan")),
                            rel_t=torch.ones(1, dtype=torch.long), seed=0)
    with pytest.raises(ConfigError, match="NaN/inf"):
        wm.generate([req])
    req.rel_poses = torch.tensor([[1e39, 0.0, 0.0]], dtype=torch.float64)  # inf as float32 actions
    with pytest.raises(ConfigError, match="float32"):
        wm.generate([req])


def test_cli_rollout_refuses_poses_whose_motion_overflows(dataset, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(dataset, data)
    for f in data.glob("*/traj_data.pkl"):  # finite float64 poses, 1e40 m apart: inf as float32 actions
        d = pickle.loads(f.read_bytes())
        pos = (np.asarray(d["position"], dtype=np.float64) * 1e40).tolist()
        f.write_bytes(pickle.dumps({"position": pos, "yaw": np.asarray(d["yaw"], dtype=np.float64).tolist()}))
    spacing = GNMDataset(data).config.metric_waypoint_spacing
    ckpt = _save(tmp_path / "c", spacing=spacing)
    out = tmp_path / "out"
    res = _cli(["rollout", "--checkpoint", ckpt, "--data", data, "--horizon", "4", "--steps", "1", "--out", out])
    _one_line_error(res, "overflows", "drnwm data check")
    assert not list(out.glob("frames/*.png"))


def test_overflowing_weights_raise_instead_of_returning_black_frames(tmp_path):
    ckpt = _save(tmp_path / "c", final_scale=1e37)  # finite weights: loading them is fine
    wm = drnwm.load(ckpt, steps=2)
    with pytest.raises(CheckpointError, match="not finite"):
        wm.rollout(_ctx(), [[0.1, 0.0, 0.0]] * 2)
    with pytest.raises(CheckpointError, match="not finite"):
        wm.predict(_ctx(), (0.1, 0.0, 0.0))
    acdit = drnwm.load(_save(tmp_path / "a", arch="acdit", final_scale=1e37), steps=2)
    with pytest.raises(CheckpointError, match="not finite"):
        acdit.rollout(_ctx(), [[0.1, 0.0, 0.0]] * 4, mode="anchor")


def test_a_checkpoint_whose_tokenizer_has_nonfinite_weights_is_refused_at_load(tmp_path):
    pytest.importorskip("diffusers")
    from safetensors.torch import load_file, save_file

    src = SHIPPED / "synthetic-ae-cdit" / "tokenizer"
    if not (src / "diffusion_pytorch_model.safetensors").is_file():
        pytest.skip("the shipped autoencoder tokenizer is not present")
    ckpt = tmp_path / "c"
    shutil.copytree(src, ckpt / "tokenizer")
    _save(ckpt, in_channels=8, input_size=16, image_size=64, tokenizer={"name": "autoencoder", "path": "tokenizer"})
    assert ModelWorldModel.from_pretrained(ckpt, steps=1).tokenizer.name == "autoencoder"  # intact: loads
    w = ckpt / "tokenizer" / "diffusion_pytorch_model.safetensors"
    state = load_file(str(w))
    name = next(k for k in sorted(state) if k.startswith("decoder.") and k.endswith("weight"))
    state[name].view(-1)[0] = float("nan")
    save_file(state, str(w))
    with pytest.raises(CheckpointError, match=r"tokenizer has non-finite \(NaN/inf\) weights"):
        ModelWorldModel.from_pretrained(ckpt, steps=1)
    # the model's own weights were refused already; they still are
    state = load_file(str(ckpt / "model.safetensors"))
    state[sorted(state)[0]].view(-1)[0] = float("inf")
    save_file(state, str(ckpt / "model.safetensors"))
    with pytest.raises(CheckpointError, match="non-finite"):
        ModelWorldModel.from_pretrained(ckpt, steps=1)


# --- M: anchor rollout beyond the AC-DiT's training chunks --------------------------------------

def test_anchor_rollout_longer_than_the_trained_chunks_is_a_clear_error(dataset, tmp_path):
    recipe = {"training": {"config": {"recipe": {"name": "acdit", "chunk_size": 2}}}}
    spacing = GNMDataset(dataset).config.metric_waypoint_spacing
    ckpt = _save(tmp_path / "a", arch="acdit", chunk_size=2, spacing=spacing, extra=recipe)
    actions = [[0.1, 0.0, 0.0]] * 8
    for switches in ({}, {"use_chunk_attn": False}):  # chunk attention off: no shape error to stop it
        wm = drnwm.load(ckpt, steps=1, **switches)
        calls = []
        inner = wm.generate
        wm.generate = lambda reqs, generator=None: calls.append(len(reqs)) or inner(reqs, generator)
        with pytest.raises(ConfigError, match=r"trained on chunks of 2 frames .*recipe\.chunk_size = 2.*"
                                              r"anchor interval 4 asks for chunks of 3 frames"):
            wm.rollout(_ctx(), actions, mode="anchor")  # default interval 4: chunks of 3
        assert not calls, "refused before the anchors were generated"
        for interval in (3, 2):  # chunks of 2 and 1 frames: within the training chunks
            assert wm.rollout(_ctx(), actions, mode="anchor", interval=interval).shape == (8, SIZE, SIZE, 3)
    # the same through `drnwm rollout`: one line, no traceback, no frames
    out = tmp_path / "out"
    res = _cli(["rollout", "--checkpoint", ckpt, "--data", dataset, "--horizon", "8", "--mode", "anchor",
                "--steps", "1", "--out", out])
    _one_line_error(res, "trained on chunks of 2 frames", "chunks of 3 frames", "at most 3")
    assert not list(out.glob("frames/*.png"))


# --- M: rollout(step=s) returns every s-th frame: say which ---------------------------------------

def test_api_rollout_with_a_step_returns_the_frame_indices(dataset, tmp_path):
    from drnwm.geometry.se2 import relative_pose

    oracle = drnwm.load("oracle", data=dataset)
    ctx, poses = drnwm.frames(dataset, "traj_0000", range(12))
    steps = relative_pose(torch.as_tensor(poses[3:-1]), torch.as_tensor(poses[4:])).numpy()[:8]
    kw = dict(units="metric", poses=poses[:4])
    with pytest.raises(ConfigError, match="return_indices=True"):
        oracle.rollout(ctx[:4], steps, step=2, **kw)  # 4 frames for 8 actions, unannounced
    frames, idx = oracle.rollout(ctx[:4], steps, step=2, return_indices=True, **kw)
    assert idx == [2, 4, 6, 8] and frames.shape == (4, SIZE, SIZE, 3)
    full, all_idx = oracle.rollout(ctx[:4], steps, return_indices=True, **kw)
    assert all_idx == list(range(1, 9)) and np.array_equal(frames, full[[i - 1 for i in idx]])
    with pytest.raises(ConfigError, match="multiple of 3"):  # the last 2 actions would be dropped
        oracle.rollout(ctx[:4], steps, step=3, return_indices=True, **kw)
    with pytest.raises(ConfigError, match="mode='anchor'"):  # anchor mode has no step: not silently ignored
        oracle.rollout(ctx[:4], steps, mode="anchor", step=2, return_indices=True, **kw)
    with pytest.raises(ConfigError, match="whole number"):
        oracle.rollout(ctx[:4], steps, step=1.5, **kw)
    res = _cli(["rollout", "--checkpoint", "oracle", "--data", dataset, "--horizon", "8", "--mode", "anchor",
                "--step", "4", "--out", tmp_path / "out"])
    _one_line_error(res, "--step 4")


# --- M: transposed poses= ------------------------------------------------------------------------

def test_transposed_poses_are_refused(dataset):
    oracle = drnwm.load("oracle", data=dataset)
    ctx, poses = drnwm.frames(dataset, "traj_0000", range(4))
    action = (0.2, 0.0, 0.1)
    right = oracle.predict(ctx, action, units="metric", poses=poses)
    for wrong in (poses.T, poses[:3], poses.reshape(-1)):
        with pytest.raises(ConfigError, match=r"poses must be \(4, 3\)"):
            oracle.predict(ctx, action, units="metric", poses=wrong)
        with pytest.raises(ConfigError, match=r"poses must be \(4, 3\)"):
            oracle.rollout(ctx, [action] * 2, units="metric", poses=wrong)
    with pytest.raises(ConfigError, match="transposed"):
        oracle.rollout(ctx, [action] * 2, units="metric", poses=poses.T)
    # square (3, 3) with 3 context frames: rows are frames (the documented convention)
    three = oracle.predict(ctx[1:], action, units="metric", poses=poses[1:])
    assert np.array_equal(three, right)
    with pytest.raises(ConfigError, match="transposed"):  # actions: one row per frame too
        oracle.rollout(ctx, np.asarray([action] * 5).T, units="metric", poses=poses)
