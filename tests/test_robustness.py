"""Adversarial inputs for the loaders: each must end in a clear `drnwm.errors` error (or a clean
report/skip), never a bare traceback, NaN, hang or silently wrong result, and must not touch the
files it was given."""

from __future__ import annotations

import hashlib
import io
import json
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from drnwm.data import safe_pickle
from drnwm.data.check import check_dataset
from drnwm.data.config import DatasetConfig
from drnwm.data.gnm import GNMDataset
from drnwm.data.testing import make_tiny_dataset
from drnwm.errors import CheckpointError, DataError, DrnwmError, UnsafePickleError

T = 8


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and ".drnwm-cache" not in p.parts}


@pytest.fixture()
def ds_root(tmp_path):
    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=1, length=T, size=(16, 16))
    return root


def _write_pkl(root: Path, obj, raw: bytes | None = None) -> None:
    (root / "traj_0" / "traj_data.pkl").write_bytes(raw if raw is not None else pickle.dumps(obj))


def _good_poses():
    rng = np.random.default_rng(0)
    return rng.normal(size=(T, 2)), rng.uniform(-3, 3, T)


# ---- traj_data.pkl
def _bad_traj_data():
    pos, yaw = _good_poses()
    return {
        "list": [pos, yaw],
        "position_T3": {"position": np.zeros((T, 3)), "yaw": yaw},
        "nan": {"position": np.where(np.arange(T)[:, None] == 3, np.nan, pos), "yaw": yaw},
        "inf": {"position": pos, "yaw": np.where(np.arange(T) == 5, np.inf, yaw)},
        "empty": {"position": np.zeros((0, 2)), "yaw": np.zeros(0)},
        "object_strings": {"position": np.array([["a", "b"]] * T, dtype=object), "yaw": yaw},
        "object_nested": {"position": np.array([[[1.0, 2.0], None]] * T, dtype=object), "yaw": yaw},
        "object_numbers": {"position": pos.astype(object), "yaw": yaw.astype(object)},
        "complex": {"position": pos.astype(np.complex128) * 1j, "yaw": yaw},
        "strings": {"position": pos.astype(str), "yaw": yaw},
        "yaw_scalar": {"position": pos, "yaw": 0.5},
        "yaw_T2": {"position": pos, "yaw": np.zeros((T, 2))},
        "missing_yaw": {"position": pos},
        "dict_of_dicts": {"position": {"x": 1}, "yaw": {"y": 2}},
        "length_differs": {"position": pos, "yaw": yaw[:-1]},
        "not_pickle": b"\x00\x01 not a pickle at all",
        "truncated": pickle.dumps({"position": pos, "yaw": yaw})[:40],
        "empty_file": b"",
    }


_NON_NUMERIC_ARRAYS = ("object_strings", "object_nested", "object_numbers", "strings")


@pytest.mark.parametrize("case", sorted(_bad_traj_data()))
def test_bad_traj_data_is_a_clear_error(ds_root, case):
    obj = _bad_traj_data()[case]
    _write_pkl(ds_root, obj, obj if isinstance(obj, bytes) else None)
    before = _digest(ds_root)
    with pytest.raises(DataError, match="traj_0|traj_data"):
        GNMDataset(ds_root).poses("traj_0")
    problems = check_dataset(ds_root, context=1, horizon=1)
    # object and string arrays are refused by the unpickler itself (it builds numeric arrays only)
    kinds = ("unsafe_pickle",) if case in _NON_NUMERIC_ARRAYS else ("malformed_pose_file", "bad_pose_shape",
                                                                      "nonfinite_pose")
    assert any(p.traj == "traj_0" and p.kind in kinds for p in problems), problems
    assert _digest(ds_root) == before


@pytest.mark.parametrize("case", ["extra_keys", "int_dtype", "yaw_T1", "float32", "lists"])
def test_acceptable_traj_data_variants(ds_root, case):
    pos, yaw = _good_poses()
    obj = {
        "extra_keys": {"position": pos, "yaw": yaw, "timestamps": np.arange(T), "note": "x"},
        "int_dtype": {"position": np.round(pos * 10).astype(np.int64), "yaw": np.zeros(T, dtype=np.int32)},
        "yaw_T1": {"position": pos, "yaw": yaw[:, None]},
        "float32": {"position": pos.astype(np.float32), "yaw": yaw.astype(np.float32)},
        "lists": {"position": pos.tolist(), "yaw": yaw.tolist()},
    }[case]
    _write_pkl(ds_root, obj)
    poses = GNMDataset(ds_root).poses("traj_0")
    assert poses.shape == (T, 3) and poses.dtype == torch.float64 and torch.isfinite(poses).all()
    want_pos = np.asarray(obj["position"], dtype=np.float64)
    assert np.allclose(poses[:, :2].numpy(), want_pos)


# ---- pickles that claim (or build) huge objects: refused fast, without allocating them
def _proto2_reduce(module: str, name: str, args: bytes) -> bytes:
    """A protocol-2 pickle calling module.name(*args) where args is a pickled tuple body."""
    return b"\x80\x02c" + module.encode() + b"\n" + name.encode() + b"\n" + args + b"R."


@pytest.mark.timeout(20)
@pytest.mark.parametrize("case", ["huge_bytearray", "huge_range_set", "huge_object_array", "nested_memo", "huge_binbytes"])
def test_gigantic_pickles_are_refused_cheaply(ds_root, case):
    big = 10**11
    if case == "huge_bytearray":  # bytearray(10**11): 100 GB of zeros
        raw = _proto2_reduce("builtins", "bytearray", b"(\x8a\x05" + big.to_bytes(5, "little") + b"t")
    elif case == "huge_range_set":  # set(range(10**11)) built while unpickling: range is not an allowed global
        rng = _proto2_reduce("builtins", "range", b"(\x8a\x05" + big.to_bytes(5, "little") + b"t")[2:-1]
        raw = b"\x80\x02c__builtin__\nset\n(" + rng + b"tR."
    elif case == "huge_object_array":  # numpy's _reconstruct with a claimed shape of 10**11 objects
        raw = (b"\x80\x02cnumpy.core.multiarray\n_reconstruct\n(cnumpy\nndarray\n(\x8a\x05"
               + big.to_bytes(5, "little") + b"tU\x01btR.")
    elif case == "nested_memo":  # a 1000^3 nested list from a few kB: pickle's memo shares the rows
        row = [1.0] * 1000
        plane = [row] * 1000
        raw = pickle.dumps({"position": [plane] * 1000, "yaw": [plane] * 1000}, protocol=2)
        assert len(raw) < 20_000
    else:  # BINBYTES8 claiming 2**62 bytes
        raw = b"\x80\x04\x8e" + (2**62).to_bytes(8, "little") + b"abc."
    _write_pkl(ds_root, None, raw)
    with pytest.raises(UnsafePickleError if case == "huge_range_set" else DataError,
                       match="'builtins.range'" if case == "huge_range_set" else None):
        GNMDataset(ds_root).poses("traj_0")


def test_nwm_index_pickles_still_load(shared_dir):
    from drnwm.data.layout import load_index

    files = sorted((shared_dir / "nwm_data_splits").rglob("*.pkl"))
    if not files:
        pytest.skip("no NWM index files in ../shared")
    for f in files[:6]:
        rows = load_index(f)
        assert rows and all(isinstance(r[0], str) for r in rows)


# ---- frames
def _jpeg(ds_root: Path, i: int) -> Path:
    return ds_root / "traj_0" / f"{i}.jpg"


@pytest.mark.parametrize("case", ["zero_byte", "truncated", "garbage", "directory"])
def test_bad_frames_are_clear_errors_and_reported(ds_root, case):
    path = _jpeg(ds_root, 2)
    data = path.read_bytes()
    if case == "zero_byte":
        path.write_bytes(b"")
    elif case == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif case == "garbage":
        path.write_bytes(b"\xff\xd8\xff" + bytes(range(256)) * 4)
    else:
        path.unlink()
        path.mkdir()
    ds = GNMDataset(ds_root)
    with pytest.raises(DataError, match=r"traj_0.*frame 2"):
        ds.frame("traj_0", 2)
    problems = [p for p in check_dataset(ds_root, context=1, horizon=1) if p.frame == 2]
    assert problems and problems[0].kind in ("undecodable_frame", "unreadable_frame")
    assert ds.frame("traj_0", 1).shape == (3, 16, 16)  # the neighbours still load


def test_png_renamed_jpg_is_accepted_by_reader_and_check(ds_root):
    """Decision: frames are identified by content (PIL sniffs the format), so a PNG named .jpg is a
    valid frame for the reader and for `data check` alike."""
    path = _jpeg(ds_root, 3)
    img = np.asarray(Image.open(path).convert("RGB"))
    buf = io.BytesIO()
    Image.fromarray(img).save(buf, format="PNG")
    path.write_bytes(buf.getvalue())
    x = GNMDataset(ds_root).frame("traj_0", 3)
    assert torch.allclose(x, torch.from_numpy(img.copy()).permute(2, 0, 1).float() / 127.5 - 1)
    assert not [p for p in check_dataset(ds_root, context=1, horizon=1) if p.frame == 3]


@pytest.mark.parametrize("case", ["fewer_frames", "more_frames"])
def test_frame_count_differs_from_pose_count(ds_root, case):
    if case == "fewer_frames":
        _jpeg(ds_root, T - 1).unlink()
    else:
        shutil.copy(_jpeg(ds_root, 0), _jpeg(ds_root, T))
    with pytest.raises(DataError, match="frames but"):
        GNMDataset(ds_root).num_frames("traj_0")
    kinds = {p.kind for p in check_dataset(ds_root, context=1, horizon=1)}
    assert "length_mismatch" in kinds


def test_trajectory_shorter_than_context_gives_no_samples(tmp_path):
    from drnwm.data.samples import AnchorSamples, ChunkSamples, OneShotSamples

    root = tmp_path / "short"
    make_tiny_dataset(root, n_traj=2, length=[3, 12], size=(16, 16))
    ds = GNMDataset(root)
    for cls, kw in ((OneShotSamples, dict(max_offset=2, end_margin=2)), (AnchorSamples, dict(max_jump=2)),
                    (ChunkSamples, dict(chunk_size=2))):
        s = cls(ds, context_size=4, use_cache=False, **kw)
        assert {traj for traj, _ in s.samples} == {"traj_1"}, cls.__name__
        item = s[len(s) - 1]
        assert (item["context_idx"] >= 0).all()
    only_short = OneShotSamples(ds, trajectories=["traj_0"], context_size=4, use_cache=False)
    assert len(only_short) == 0
    assert any(p.kind == "too_short" and p.traj == "traj_0" for p in check_dataset(root, context=4, horizon=2))


# ---- index files
def test_index_case_outside_trajectory_is_refused(ds_root, tmp_path):
    from drnwm.data.layout import load_index, validate_index

    good, bad_time, bad_offset, bad_traj = ("traj_0", 4, -2, 2), ("traj_0", T + 5, 0, 1), ("traj_0", 4, 0, T), ("nope", 1, 0, 1)
    ds = GNMDataset(ds_root)
    assert validate_index([good], ds) == [good]
    for case in (bad_time, bad_offset, bad_traj, ("traj_0", 1, 3, 2)):
        p = tmp_path / "idx.pkl"
        p.write_bytes(pickle.dumps([good, case]))
        rows = load_index(p)
        with pytest.raises(DataError, match="entry 1"):
            validate_index(rows, ds, source=str(p))
    for raw in (pickle.dumps({"a": 1}), pickle.dumps([("t", "x", 0, 1)]), pickle.dumps([("t", 1, 0)]), b"junk"):
        p.write_bytes(raw)
        with pytest.raises(DataError):
            load_index(p)


# ---- camera.json
def _camera_json(root: Path) -> dict:
    return json.loads((root / "camera.json").read_text())


@pytest.mark.parametrize("case", ["missing_field", "extra_field", "negative_focal", "zero_width", "nan_cx",
                                  "string_fx", "not_json", "camera_list", "no_spacing", "negative_spacing",
                                  "bad_image_size", "top_level_list"])
def test_bad_camera_json_is_a_clear_error(ds_root, case):
    meta = _camera_json(ds_root)
    cam = meta["camera"]
    text = None
    if case == "missing_field":
        del cam["fy"]
    elif case == "extra_field":
        cam["k1"] = 0.1
    elif case == "negative_focal":
        cam["fx"] = -16.0
    elif case == "zero_width":
        cam["width"] = 0
    elif case == "nan_cx":
        text = json.dumps(meta).replace(f'"cx": {cam["cx"]}', '"cx": NaN')
    elif case == "string_fx":
        cam["fx"] = "sixteen"
    elif case == "not_json":
        text = '{"camera": {'
    elif case == "camera_list":
        meta["camera"] = [1, 2, 3]
    elif case == "no_spacing":
        del meta["metric_waypoint_spacing"]
    elif case == "negative_spacing":
        meta["metric_waypoint_spacing"] = -0.25
    elif case == "bad_image_size":
        meta["image_size"] = [0, 16]
    else:
        text = "[1, 2]"
    (ds_root / "camera.json").write_text(text if text is not None else json.dumps(meta))
    before = _digest(ds_root)
    with pytest.raises(DataError, match="camera.json"):
        DatasetConfig.from_dir(ds_root)
    with pytest.raises(DataError):
        GNMDataset(ds_root)
    assert any(p.kind == "bad_camera_json" for p in check_dataset(ds_root, context=1, horizon=1))
    assert _digest(ds_root) == before


# ---- model files
@pytest.fixture(scope="module")
def saved_model(tmp_path_factory):
    from drnwm.models.cdit import CDiT, CDiTConfig
    from drnwm.models.checkpoint import save_pretrained

    cfg = CDiTConfig(input_size=8, in_channels=4, patch_size=2, hidden_size=32, depth=1, num_heads=2, context_size=1)
    model = CDiT(cfg)
    d = tmp_path_factory.mktemp("pretrained") / "m"
    save_pretrained(model, d)
    return d, model


@pytest.mark.parametrize("case", ["malformed_json", "unknown_arch", "not_a_dict", "no_model_section",
                                  "bad_model_field", "misshaped_tensor", "missing_tensor", "extra_tensor",
                                  "nan_tensor", "garbage_safetensors", "missing_safetensors", "wrong_dtype_field"])
def test_from_pretrained_bad_files(saved_model, tmp_path, case):
    from safetensors.torch import load_file, save_file

    from drnwm.models.checkpoint import from_pretrained

    src, _ = saved_model
    d = tmp_path / "m"
    shutil.copytree(src, d)
    cfg_path, w_path = d / "config.json", d / "model.safetensors"
    cfg = json.loads(cfg_path.read_text())
    state = load_file(str(w_path))
    key = "x_embedder.proj.weight"
    if case == "malformed_json":
        cfg_path.write_text(cfg_path.read_text()[:-5])
    elif case == "unknown_arch":
        cfg["arch"] = "UNet"
    elif case == "not_a_dict":
        cfg = [cfg]
    elif case == "no_model_section":
        del cfg["model"]
    elif case == "bad_model_field":
        cfg["model"]["warp_drive"] = True
    elif case == "wrong_dtype_field":
        cfg["model"]["depth"] = "deep"
    elif case == "misshaped_tensor":
        state[key] = torch.zeros(3, 3)
    elif case == "missing_tensor":
        del state[key]
    elif case == "extra_tensor":
        state["bonus.weight"] = torch.zeros(1)
    elif case == "nan_tensor":
        state[key] = torch.full_like(state[key], float("nan"))
    elif case == "garbage_safetensors":
        w_path.write_bytes(b"\xff" * 64)
    else:
        w_path.unlink()
    if case not in ("malformed_json",):
        cfg_path.write_text(json.dumps(cfg))
    if case in ("misshaped_tensor", "missing_tensor", "extra_tensor", "nan_tensor"):
        save_file(state, str(w_path))
    before = _digest(d)
    with pytest.raises(CheckpointError, match=r"config\.json|model\.safetensors"):
        from_pretrained(d)
    assert _digest(d) == before


def test_from_pretrained_round_trip_still_works(saved_model):
    from drnwm.models.checkpoint import from_pretrained

    d, model = saved_model
    loaded, _ = from_pretrained(d)
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v)


class _Disallowed:
    def __init__(self):
        self.x = 1


def _evil(path):
    return path


@pytest.mark.parametrize("case", ["lambda", "class", "function", "os_system", "not_a_zip"])
def test_nwm_checkpoint_with_code_is_refused(tmp_path, case):
    from drnwm.models.checkpoint import load_nwm_checkpoint, read_nwm_file

    path = tmp_path / "nwm.pth.tar"
    marker = tmp_path / "pwned"
    if case == "not_a_zip":
        path.write_bytes(b"PK\x03\x04 definitely not a checkpoint")
    elif case == "os_system":
        class Evil:
            def __reduce__(self):
                return (Path.touch, (marker,))

        torch.save({"ema": {}, "args": Evil()}, path)
    else:
        payload = {"lambda": lambda x: x, "class": _Disallowed(), "function": _evil}[case]
        try:
            torch.save({"ema": {"w": torch.zeros(1)}, "args": payload}, path)
        except (pickle.PicklingError, AttributeError, TypeError):
            # torch.save cannot pickle a lambda: write the same checkpoint with the lambda's global
            # (a module-level function standing in for it), which is what a hostile file would hold.
            torch.save({"ema": {"w": torch.zeros(1)}, "args": _evil}, path)
    with pytest.raises(CheckpointError, match="nwm.pth.tar"):
        read_nwm_file(path)
    with pytest.raises(CheckpointError):
        load_nwm_checkpoint(path)
    assert not marker.exists()


def test_nwm_checkpoint_that_is_not_a_dict_or_lacks_ema(tmp_path):
    from drnwm.models.checkpoint import load_nwm_checkpoint

    path = tmp_path / "nwm.pth.tar"
    torch.save([torch.zeros(1)], path)
    with pytest.raises(CheckpointError, match="dict"):
        load_nwm_checkpoint(path)
    torch.save({"model": {}}, path)
    with pytest.raises(CheckpointError, match="ema"):
        load_nwm_checkpoint(path)
    torch.save({"ema": {"pos_embed": torch.zeros(1)}}, path)
    with pytest.raises(CheckpointError):
        load_nwm_checkpoint(path)


def test_errors_are_drnwm_errors():
    assert issubclass(UnsafePickleError, DataError) and issubclass(DataError, DrnwmError)
    with pytest.raises(UnsafePickleError, match="posix.system|os.system"):
        safe_pickle.loads(b"cos\nsystem\n(S'true'\ntR.")


# ---- S3: non-finite training (absurd poses, lr=inf) stops with a clear error; nothing non-finite is saved
def _train_cfg(data: Path, out: Path, **extra):
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_train_common import REPO, tiny_overrides

    from drnwm.train import load_config

    over = {"train.steps": 2, "train.ckpt_every": 1, **extra}
    return load_config(REPO / "configs" / "synthetic-tiny-cdit.yaml", tiny_overrides(data, out, **over))


def _absurd_poses(root: Path, names: list[str], length: int) -> None:
    pos = np.zeros((length, 2))
    pos[:, 0] = np.where(np.arange(length) % 2 == 0, 1e308, -1e308)  # finite, but the steps overflow
    for name in names:
        (root / name / "traj_data.pkl").write_bytes(pickle.dumps({"position": pos, "yaw": np.zeros(length)}))


def _two_trajectory_root(tmp_path: Path, name: str, length: int) -> Path:
    """A tiny 16 px dataset of traj_0, traj_1 (both in the train split)."""
    root = tmp_path / name
    make_tiny_dataset(root, n_traj=2, length=length, size=(16, 16), splits={"train": ["traj_0", "traj_1"]})
    return root


@pytest.fixture()
def train_root(tmp_path):
    return _two_trajectory_root(tmp_path, "train_ds", 20)


def test_absurd_poses_stop_training_with_a_clear_error(train_root, tmp_path):
    from drnwm.errors import TrainingError
    from drnwm.train import train

    _absurd_poses(train_root, ["traj_0", "traj_1"], 20)
    with pytest.raises(TrainingError, match=r"step 1: non-finite loss.*traj_[01]"):
        train(_train_cfg(train_root, tmp_path / "run"))
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


def test_nonfinite_weights_are_never_saved(train_root, tmp_path):
    from drnwm.errors import TrainingError
    from drnwm.train import train

    cfg = _train_cfg(train_root, tmp_path / "run")
    cfg.optim.lr = float("inf")  # past the config check: the first update makes every weight non-finite
    with pytest.raises(TrainingError, match=r"step 1: non-finite weights"):
        train(cfg)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("value", [".inf", "-.inf", ".nan", "inf", "nan", "1e400"])
def test_config_rejects_nonfinite_numbers(value):
    from drnwm.errors import ConfigError
    from drnwm.train import load_config

    with pytest.raises(ConfigError, match="optim.lr"):
        load_config(None, [f"optim.lr={value}"])
    with pytest.raises(ConfigError, match="masks.alpha"):
        load_config(None, [f"masks.alpha={value}"])


def test_config_rejects_an_absurd_lr():
    from drnwm.errors import ConfigError
    from drnwm.train import load_config

    with pytest.raises(ConfigError, match="optim.lr"):
        load_config(None, ["optim.lr=1e38"])  # torch's AdamW raised a bare RuntimeError (float overflow)


def test_export_refuses_nonfinite_weights(train_root, tmp_path):
    from drnwm.train import export_checkpoint, train

    train(_train_cfg(train_root, tmp_path / "run", **{"train.steps": 1}))
    ckpt = tmp_path / "run" / "checkpoint.pt"
    ck = torch.load(ckpt, weights_only=True)
    key = next(k for k, v in ck["ema"].items() if v.is_floating_point())
    ck["ema"][key] = torch.full_like(ck["ema"][key], float("nan"))
    torch.save(ck, ckpt)
    with pytest.raises(CheckpointError, match="NaN or infinite"):
        export_checkpoint(ckpt, tmp_path / "out")
    assert not (tmp_path / "out" / "model.safetensors").exists()
    export_checkpoint(ckpt, tmp_path / "out_model", which="model")  # the raw weights are still fine
    ck["model"][key] = torch.full_like(ck["model"][key], 1e6)  # finite in fp32, inf in fp16
    torch.save(ck, ckpt)
    with pytest.raises(CheckpointError, match="overflow fp16"):
        export_checkpoint(ckpt, tmp_path / "out16", which="model")


# ---- S3: `data check` flags physically absurd poses and non-finite actions
def test_absurd_poses_are_flagged_by_check(ds_root):
    _absurd_poses(ds_root, ["traj_0"], T)  # finite, so the reader accepts them; the steps overflow to inf
    problems = check_dataset(ds_root, context=1, horizon=1)
    kinds = {p.kind for p in problems if p.traj == "traj_0"}
    assert {"absurd_pose_step", "nonfinite_action"} <= kinds, problems
    step = next(p for p in problems if p.kind == "absurd_pose_step")
    assert step.frame == 1 and "7 pose step(s)" in step.message


def test_check_pose_step_bound_is_configurable(ds_root):
    pos, yaw = _good_poses()
    pos[5:] += 150.0  # one 150 m jump between frames 4 and 5
    _write_pkl(ds_root, {"position": pos, "yaw": yaw})
    flagged = [p for p in check_dataset(ds_root, context=1, horizon=1) if p.kind == "absurd_pose_step"]
    assert [p.frame for p in flagged] == [5]
    assert not [p for p in check_dataset(ds_root, context=1, horizon=1, max_step=1000.0)
                if p.kind in ("absurd_pose_step", "nonfinite_action")]
    with pytest.raises(DrnwmError, match="max-step"):
        check_dataset(ds_root, max_step=float("nan"))


def test_check_on_a_clean_dataset_has_no_motion_problems(ds_root):
    assert check_dataset(ds_root, context=1, horizon=4) == []


# ---- S4: frames of other PIL modes are converted with scaling (16-bit is not clipped to white) or refused
def _frame_in_mode(mode: str) -> tuple[bytes, np.ndarray]:
    """(file bytes, the RGB uint8 picture the reader must produce) for a 16 x 16 frame in `mode`."""
    yy, xx = np.mgrid[0:16, 0:16]
    g8 = (xx * 16 + yy).astype(np.uint8)
    buf = io.BytesIO()
    if mode == "I;16":
        g16 = g8.astype(np.uint16) * 256 + 200  # >> 8 gives g8 back (convert("RGB") clipped it to 255)
        Image.fromarray(g16).save(buf, format="PNG")
        want = np.repeat(g8[..., None], 3, 2)
    elif mode == "I":
        Image.fromarray(g8.astype(np.int32) * 256).save(buf, format="TIFF")
        want = np.repeat(g8[..., None], 3, 2)
    elif mode == "L":
        Image.fromarray(g8).save(buf, format="PNG")
        want = np.repeat(g8[..., None], 3, 2)
    elif mode == "LA":
        Image.fromarray(np.stack([g8, np.full_like(g8, 128)], -1), mode="LA").save(buf, format="PNG")
        want = np.repeat(g8[..., None], 3, 2)
    elif mode == "RGBA":
        rgb = np.stack([g8, 255 - g8, np.full_like(g8, 9)], -1)
        Image.fromarray(np.concatenate([rgb, np.full_like(g8, 7)[..., None]], -1), mode="RGBA").save(buf, format="PNG")
        want = rgb
    elif mode == "P":
        p = Image.fromarray((g8 // 16).astype(np.uint8), mode="L").convert("P")
        p.putpalette([v for i in range(256) for v in (i * 16 % 256, 255 - i * 16 % 256, 3)])
        p.info["transparency"] = bytes([0] + [255] * 255)  # index 0 transparent, as bytes
        p.save(buf, format="PNG", transparency=bytes([0] + [255] * 255))
        idx = (g8 // 16).astype(np.int64)
        want = np.stack([idx * 16 % 256, 255 - idx * 16 % 256, np.full_like(idx, 3)], -1).astype(np.uint8)
    elif mode == "CMYK":
        Image.new("CMYK", (16, 16), (0, 255, 255, 0)).save(buf, format="TIFF")
        want = np.tile(np.array([255, 0, 0], np.uint8), (16, 16, 1))
    elif mode == "1":
        Image.fromarray(g8 >= 128).save(buf, format="PNG")
        want = np.repeat(np.where(g8 >= 128, 255, 0).astype(np.uint8)[..., None], 3, 2)
    else:
        raise AssertionError(mode)
    return buf.getvalue(), want


@pytest.mark.parametrize("mode", ["I;16", "I", "L", "LA", "RGBA", "P", "CMYK", "1"])
def test_frame_modes_are_converted_with_scaling(ds_root, mode):
    import warnings

    raw, want = _frame_in_mode(mode)
    _jpeg(ds_root, 2).write_bytes(raw)
    with Image.open(_jpeg(ds_root, 2)) as im:
        assert im.mode == mode
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. PIL's "palette images with transparency ..." warning
        x = GNMDataset(ds_root).frame("traj_0", 2)
    got = ((x + 1) * 127.5).round().to(torch.uint8).permute(1, 2, 0).numpy()
    assert np.array_equal(got, want), (mode, got[..., 0], want[..., 0])
    assert not [p for p in check_dataset(ds_root, context=1, horizon=1) if p.frame == 2]


def test_sixteen_bit_white_is_white_and_mid_grey_is_mid_grey(ds_root):
    buf = io.BytesIO()
    Image.fromarray(np.where(np.arange(16)[None, :] < 8, 65535, 32896).astype(np.uint16).repeat(16, 0)).save(buf, format="PNG")
    _jpeg(ds_root, 1).write_bytes(buf.getvalue())
    x = GNMDataset(ds_root).frame("traj_0", 1)
    assert torch.allclose(x[:, :, :8], torch.ones(())) and torch.allclose(x[:, :, 8:], torch.tensor(128 / 127.5 - 1), atol=1e-6)


@pytest.mark.parametrize("decode", [True, False])
def test_float_frames_are_refused_by_reader_and_check(ds_root, decode):
    buf = io.BytesIO()
    Image.fromarray(np.random.default_rng(0).random((16, 16)).astype(np.float32)).save(buf, format="TIFF")
    _jpeg(ds_root, 4).write_bytes(buf.getvalue())
    with pytest.raises(DataError, match=r"traj_0.*frame 4.*float"):
        GNMDataset(ds_root).frame("traj_0", 4)
    problems = [p for p in check_dataset(ds_root, context=1, horizon=1, decode=decode) if p.frame == 4]
    assert [p.kind for p in problems] == ["unsupported_frame_mode"]


# ---- S5: a missing split is an error naming the split and the splits that exist
def _main(monkeypatch, capsys, *args: str) -> tuple[int, str]:
    """`drnwm ARGS` in-process through the real entry point: (exit code, stderr)."""
    import sys

    from drnwm.cli import main

    monkeypatch.setattr(sys, "argv", ["drnwm", *args])
    with pytest.raises(SystemExit) as e:
        main()
    return e.value.code, capsys.readouterr().err


@pytest.fixture()
def split_root(tmp_path):
    root = tmp_path / "split_ds"
    make_tiny_dataset(root, n_traj=3, length=20, size=(16, 16), splits={"train": ["traj_0", "traj_1"], "test": ["traj_2"]})
    return root


def test_missing_split_is_an_error_for_rollout_cases(split_root):
    from drnwm.rollout.cases import index_rows, load_cases

    ds = GNMDataset(split_root)
    with pytest.raises(DataError, match=r"no split 'nosuch'.*'test', 'train'"):
        index_rows(ds, horizon=4, split="nosuch")
    with pytest.raises(DataError, match="nosuch"):
        load_cases(ds, 4, [0], split="nosuch")
    assert {t for t, _ in index_rows(ds, horizon=4, split="test")} == {"traj_2"}  # the split that exists


def test_dataset_without_splits_says_so(tmp_path):
    root = tmp_path / "nosplits"
    make_tiny_dataset(root, n_traj=1, length=12, size=(16, 16))
    with pytest.raises(DataError, match="no split exists"):
        GNMDataset(root).trajectories("test")


def test_rollout_cli_with_a_missing_split_exits_2(tmp_path, monkeypatch, capsys):
    world = pytest.importorskip("drnwm.synthetic")
    root = tmp_path / "synth"
    world.generate_dataset(root, trajectories=2, frames=24, size=8, seed=0, test_fraction=0.5, progress=False)
    code, err = _main(monkeypatch, capsys, "rollout", "--checkpoint", "oracle", "--data", str(root),
                      "--split", "nosuch", "--horizon", "4", "--out", str(tmp_path / "out"))
    assert code == 2 and "nosuch" in err and "'test', 'train'" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_planning_prior_from_a_missing_split_is_an_error(tmp_path):
    from drnwm.planning.cem import prior_from_dataset

    root = tmp_path / "only_test"
    make_tiny_dataset(root, n_traj=2, length=12, size=(16, 16), splits={"test": ["traj_0"]})
    ds = GNMDataset(root)
    with pytest.raises(DataError, match=r"no split 'train'.*'test'"):  # was: silently fitted on the test split
        prior_from_dataset(ds)
    assert "all trajectories" in prior_from_dataset(ds, split=None).source


# ---- S1: the latent cache is keyed by its inputs; a stale shard is re-encoded, never reused
def _pixel():
    from drnwm.tokenizers import build_tokenizer

    return build_tokenizer({"name": "pixel", "space_to_depth": 2})


def _assert_latents_match_frames(cache_dir: Path, root: Path) -> None:
    from drnwm.data.latent_cache import LatentCache

    ds, cache, tok = GNMDataset(root), LatentCache(cache_dir), _pixel()
    for traj in ds.trajectories():
        n = ds.num_frames(traj)
        want = tok.encode(ds.frames(traj, range(n)), sample=False)
        assert torch.allclose(cache.frames(traj, range(n)), want, atol=1e-6), traj
    cache.check_compatible(ds)


def test_regenerated_dataset_is_reencoded_not_reused(tmp_path, monkeypatch, capsys):
    """The issue's reproduction: world generate --seed 1; data encode; world generate --seed 2; data encode."""
    pytest.importorskip("drnwm.synthetic")
    d, lat = tmp_path / "D", tmp_path / "lat"
    gen = ["world", "generate", "--out", str(d), "--trajectories", "2", "--frames", "6", "--size", "16",
           "--no-progress", "--test-fraction", "0.5"]
    enc = ["data", "encode", str(d), "--space-to-depth", "2", "--out", str(lat)]
    assert _main(monkeypatch, capsys, *gen, "--seed", "1")[0] == 0
    assert _main(monkeypatch, capsys, *enc)[0] == 0
    _assert_latents_match_frames(lat, d)
    assert _main(monkeypatch, capsys, *gen, "--seed", "2")[0] == 0
    assert _main(monkeypatch, capsys, *enc)[0] == 0
    _assert_latents_match_frames(lat, d)  # was: up to 1.9 off (the seed-1 latents)


def test_edited_frame_or_pose_file_makes_its_shard_stale(tmp_path):
    import os

    from drnwm.data.latent_cache import LatentCache, encode_dataset

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=3, length=6, size=(16, 16), seed=0)
    lat = encode_dataset(root, _pixel(), out=tmp_path / "lat", shard_size=1, progress=False)
    shards = {p.name: p.stat().st_mtime_ns for p in lat.glob("shard-*.safetensors")}
    # an edited pose file of the same size, saved later
    pkl = root / "traj_1" / "traj_data.pkl"
    data = pickle.loads(pkl.read_bytes())
    data["yaw"] = data["yaw"][::-1].copy()
    raw = pickle.dumps(data)
    assert len(raw) == pkl.stat().st_size
    st = pkl.stat()
    pkl.write_bytes(raw)
    os.utime(pkl, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000_000))
    with pytest.raises(DataError, match=r"changed since they were encoded.*'traj_1'"):
        LatentCache(lat).check_compatible(GNMDataset(root))
    # a replaced frame (another picture)
    shutil.copy(root / "traj_2" / "0.jpg", root / "traj_2" / "3.jpg")
    with pytest.raises(DataError, match=r"2 trajectory\(ies\).*'traj_1', 'traj_2'"):
        LatentCache(lat).check_compatible(GNMDataset(root))
    encode_dataset(root, _pixel(), out=lat, shard_size=1, progress=False)
    now = {p.name: p.stat().st_mtime_ns for p in lat.glob("shard-*.safetensors")}
    assert now["shard-00000.safetensors"] == shards["shard-00000.safetensors"]  # traj_0 unchanged: reused
    assert now["shard-00001.safetensors"] != shards["shard-00001.safetensors"]
    assert now["shard-00002.safetensors"] != shards["shard-00002.safetensors"]
    _assert_latents_match_frames(lat, root)


def test_training_refuses_a_stale_latent_cache(train_root, tmp_path):
    from drnwm.data.latent_cache import encode_dataset
    from drnwm.train import train

    lat = encode_dataset(train_root, _pixel(), out=tmp_path / "lat", progress=False)
    make_tiny_dataset(train_root, n_traj=2, length=20, size=(16, 16), seed=5)  # regenerated in place
    with pytest.raises(DataError, match=r"changed since they were encoded.*traj_"):
        train(_train_cfg(train_root, tmp_path / "run", **{"data.latent_cache": str(lat)}))


def test_latent_cache_without_fingerprints_is_refused_for_training(tmp_path):
    from drnwm.data.latent_cache import LatentCache, encode_dataset

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=1, length=6, size=(16, 16))
    lat = encode_dataset(root, _pixel(), out=tmp_path / "lat", progress=False)
    m = json.loads((lat / "manifest.json").read_text())
    del m["inputs"]  # as an older drnwm wrote it
    (lat / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(DataError, match="no fingerprints"):
        LatentCache(lat).check_compatible(GNMDataset(root))
    encode_dataset(root, _pixel(), out=lat, progress=False)  # re-encodes (nothing provably fresh)
    LatentCache(lat).check_compatible(GNMDataset(root))


@pytest.mark.parametrize("opt", [["--shard-size", "-1"], ["--shard-size", "0"], ["--batch-size", "0"],
                                 ["--dtype", "float64"], ["--image-size", "0"]])
def test_invalid_encode_options_exit_2(ds_root, tmp_path, monkeypatch, capsys, opt):
    code, err = _main(monkeypatch, capsys, "data", "encode", str(ds_root), "--out", str(tmp_path / "lat"), *opt)
    assert code == 2 and (opt[0] in err or "dtype" in err), err
    assert "Traceback" not in err and not (tmp_path / "lat").exists()


def test_encode_shard_size_one_keeps_every_trajectory(tmp_path):
    from drnwm.data.latent_cache import LatentCache, encode_dataset

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=3, length=5, size=(16, 16))
    with pytest.raises(DrnwmError, match="shard-size"):
        encode_dataset(root, _pixel(), out=tmp_path / "bad", shard_size=-1, progress=False)
    lat = encode_dataset(root, _pixel(), out=tmp_path / "lat", shard_size=1, progress=False)
    assert sorted(LatentCache(lat).trajectories()) == ["traj_0", "traj_1", "traj_2"]


# ---- S2: the mask cache is keyed by its chunk, stride and data; training checks them
def _mask_cache(root: Path, out: Path, chunk: int = 3):
    from drnwm.masks.cache import build_cache
    from drnwm.masks.epipolar import MaskConfig

    return build_cache(root, out, source="poses", cfg=MaskConfig(image_size=(16, 16), grid=(4, 4)), chunk=chunk,
                       workers=1, split="train", progress=False)


@pytest.fixture()
def mask_root(tmp_path):
    return _two_trajectory_root(tmp_path, "mask_ds", 10)


def test_mask_cache_chunk_change_rebuilds(mask_root, tmp_path):
    from safetensors.numpy import load_file

    from drnwm.masks.cache import triplets

    a = _mask_cache(mask_root, tmp_path / "mc", chunk=3)
    b = _mask_cache(mask_root, tmp_path / "mc", chunk=2)
    assert a != b  # was: the same folder, its chunk-3 shards untouched, config.json saying chunk 2
    for folder, k in ((a, 3), (b, 2)):
        assert json.loads((folder / "config.json").read_text())["chunk"] == k
        index = load_file(str(folder / "traj_0.safetensors"))["index"]
        assert [tuple(r) for r in index.tolist()] == [(p, g) for p, g, _ in triplets(10, k)]


def test_mask_cache_rebuilds_shards_of_changed_data(mask_root, tmp_path):
    from drnwm.data.fingerprint import trajectory_fingerprint
    from drnwm.masks.cache import MaskCache, _shard_inputs

    folder = _mask_cache(mask_root, tmp_path / "mc")
    t0 = (folder / "traj_0.safetensors").stat().st_mtime_ns
    make_tiny_dataset(mask_root, n_traj=2, length=10, size=(16, 16), seed=7)  # regenerated in place
    with pytest.raises(DataError, match=r"changed since their masks were built.*'traj_0', 'traj_1'"):
        MaskCache(folder).check_compatible(GNMDataset(mask_root), chunk_size=3)
    assert _mask_cache(mask_root, tmp_path / "mc") == folder
    assert (folder / "traj_0.safetensors").stat().st_mtime_ns != t0
    for t in ("traj_0", "traj_1"):
        assert _shard_inputs(folder / f"{t}.safetensors") == trajectory_fingerprint(mask_root, t)
    MaskCache(folder).check_compatible(GNMDataset(mask_root), chunk_size=3)


def test_mask_cache_check_refuses_other_chunks_strides_and_old_caches(mask_root, tmp_path):
    from drnwm.errors import ConfigError
    from drnwm.masks.cache import MaskCache

    folder = _mask_cache(mask_root, tmp_path / "mc", chunk=2)
    cache, ds = MaskCache(folder), GNMDataset(mask_root)
    cache.check_compatible(ds, chunk_size=2, context_size=4)
    with pytest.raises(ConfigError, match=r"K = 2.*chunk_size = 3.*--chunk 3"):
        cache.check_compatible(ds, chunk_size=3)
    with pytest.raises(ConfigError, match="stride"):
        cache.check_compatible(ds, chunk_size=2, strides=(1, 2))
    with pytest.raises(ConfigError, match="context"):
        cache.check_compatible(ds, chunk_size=2, context_size=2)
    cfg = json.loads((folder / "config.json").read_text())
    for k in ("format", "chunk"):
        cfg.pop(k)
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(DataError, match="older drnwm"):
        MaskCache(folder).check_compatible(ds, chunk_size=2)


def test_acdit_training_refuses_a_mask_cache_of_another_chunk(train_root, tmp_path):
    from drnwm.errors import ConfigError
    from drnwm.train import train

    base = tmp_path / "base"
    train(_train_cfg(train_root, base, **{"train.steps": 1}))
    folder = _mask_cache(train_root, tmp_path / "mc", chunk=2)
    import sys

    sys.path.insert(0, str(Path(__file__).parent))
    from test_train_common import REPO, tiny_overrides

    from drnwm.train import load_config

    cfg = load_config(REPO / "configs" / "synthetic-tiny-acdit.yaml", tiny_overrides(train_root, tmp_path / "run", **{
        "recipe.init": base / "checkpoint.pt", "masks.source": "cache", "masks.cache": folder, "train.steps": 1,
        "recipe.chunk_fraction": 1.0, "recipe.chunk_size": 3}))
    with pytest.raises(ConfigError, match=r"built for chunks of K = 2.*chunk_size = 3"):
        train(cfg)
    assert not (tmp_path / "run" / "checkpoint.pt").exists()


@pytest.mark.parametrize("opt", [["--chunk", "0"], ["--workers", "0"], ["--sift-upscale", "-1"],
                                 ["--source", "nosuch"], ["--matcher", "nosuch"], ["--matcher", "loftr"]])
def test_invalid_masks_build_options_exit_2(mask_root, tmp_path, monkeypatch, capsys, opt):
    code, err = _main(monkeypatch, capsys, "masks", "build", "--data", str(mask_root), "--out", str(tmp_path / "mc"),
                      *opt)
    assert code == 2 and opt[0] in err and "Traceback" not in err, err
    assert not (tmp_path / "mc").exists()


# ---- issue 17, the remaining defects: each test is the reproduction
def _main_out(monkeypatch, capsys, *args: str) -> tuple[int, str, str]:
    """`drnwm ARGS` in-process: (exit code, stdout, stderr)."""
    import sys

    from drnwm.cli import main

    monkeypatch.setattr(sys, "argv", ["drnwm", *args])
    with pytest.raises(SystemExit) as e:
        main()
    got = capsys.readouterr()
    return e.value.code, got.out, got.err


def _tiny_cdit_state():
    from drnwm.models.cdit import CDiT, CDiTConfig

    # CDiT-micro's width, depth and heads: an NWM file records no head count, its preset does
    cfg = CDiTConfig(input_size=8, in_channels=4, patch_size=2, hidden_size=64, depth=2, num_heads=2, context_size=1)
    return CDiT(cfg).state_dict()


def _nwm_file(path: Path, ema) -> Path:
    import argparse

    torch.save({"ema": ema, "model": ema, "args": argparse.Namespace(model="CDiT-micro"), "epoch": 0}, path)
    return path


def test_convert_nwm_refuses_nan_weights(tmp_path, monkeypatch, capsys):
    state = _tiny_cdit_state()
    state["blocks.0.mlp.fc1.weight"][0, 0] = float("nan")  # was: written to model.safetensors, exit 0
    ckpt = _nwm_file(tmp_path / "nan.pth.tar", state)
    code, _, err = _main_out(monkeypatch, capsys, "convert-nwm", str(ckpt), str(tmp_path / "out"))
    assert code == 2 and "non-finite" in err and "blocks.0.mlp.fc1.weight" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()
    ok = _nwm_file(tmp_path / "ok.pth.tar", _tiny_cdit_state())  # finite weights still convert
    code, out, _ = _main_out(monkeypatch, capsys, "convert-nwm", str(ok), str(tmp_path / "out"))
    assert code == 0 and (tmp_path / "out" / "model.safetensors").is_file()


def _no_build(monkeypatch):
    import drnwm.models.checkpoint as ck

    def refuse(*a, **k):
        raise AssertionError("the model was built before its size was checked")

    monkeypatch.setattr(ck, "CDiT", refuse)
    monkeypatch.setattr(ck, "ACDiT", refuse)


@pytest.mark.timeout(30)
def test_nwm_checkpoint_whose_keys_imply_a_huge_model_is_refused_unbuilt(tmp_path, monkeypatch):
    from drnwm.models.checkpoint import load_nwm_checkpoint

    state = _tiny_cdit_state()
    state["blocks.999999.norm1.weight"] = torch.zeros(1)  # depth 10**6 from one tiny tensor
    path = _nwm_file(tmp_path / "huge.pth.tar", state)
    _no_build(monkeypatch)
    with pytest.raises(CheckpointError, match=r"huge.pth.tar.*parameters.*limit.*DRNWM_MAX_PARAMS"):
        load_nwm_checkpoint(path)


@pytest.mark.timeout(30)
def test_config_json_describing_a_huge_model_is_refused_unbuilt(saved_model, tmp_path, monkeypatch):
    from drnwm.models.checkpoint import from_pretrained

    src, _ = saved_model
    d = tmp_path / "m"
    shutil.copytree(src, d)
    cfg = json.loads((d / "config.json").read_text())
    cfg["model"]["depth"] = 10**6  # was: allocated until killed
    (d / "config.json").write_text(json.dumps(cfg))
    with monkeypatch.context() as m:
        _no_build(m)
        with pytest.raises(CheckpointError, match=r"config\.json.*parameters.*DRNWM_MAX_PARAMS"):
            from_pretrained(d)
    # the limit is an override: a lower one refuses the small model, max_params= raises it again
    monkeypatch.setenv("DRNWM_MAX_PARAMS", "1000")
    with pytest.raises(CheckpointError, match="limit is 1e"):
        from_pretrained(src)
    assert from_pretrained(src, max_params=10**8)[0] is not None


def test_nwm_checkpoint_whose_ema_is_a_list_is_a_clear_error(tmp_path, monkeypatch, capsys):
    from drnwm.models.checkpoint import load_nwm_checkpoint

    path = _nwm_file(tmp_path / "list.pth.tar", [torch.zeros(1)])
    with pytest.raises(CheckpointError, match=r"'ema' entry is a list"):
        load_nwm_checkpoint(path)
    torch.save({"ema": {"pos_embed": "not a tensor"}}, path)
    with pytest.raises(CheckpointError, match="non-tensor"):
        load_nwm_checkpoint(path)
    code, _, err = _main_out(monkeypatch, capsys, "convert-nwm", str(path), str(tmp_path / "o"))
    assert code == 2 and "Traceback" not in err


def test_refused_checkpoint_global_is_named_without_torchs_advice(tmp_path):
    from drnwm.models.checkpoint import read_nwm_file

    class Evil:
        def __reduce__(self):
            import os

            return (os.system, ("true",))

    path = tmp_path / "evil.pth.tar"
    torch.save({"ema": {}, "args": Evil()}, path)
    torch.save({"ema": {}, "args": _Disallowed()}, tmp_path / "cls.pth.tar")
    for p, name in ((path, "system"), (tmp_path / "cls.pth.tar", "_Disallowed")):
        with pytest.raises(CheckpointError) as e:
            read_nwm_file(p)
        msg = str(e.value)
        assert "references the global" in msg and name in msg, msg
        assert "weights_only" not in msg  # torch's "re-run with weights_only=False" must never reach users


def _memo_set_bomb(k: int, n: int = 10**7) -> bytes:
    """[set(r), set(r), ...] with r = range(n) memoised once: each repetition costs 6 bytes."""
    return (b"\x80\x02c__builtin__\nset\nq\x00c__builtin__\nxrange\n(J" + n.to_bytes(4, "little") + b"tRq\x01"
            + b"]q\x02(" + b"h\x00h\x01\x85R" * k + b"e.")


def _memo_list_set_bomb(k: int, n: int = 10**5) -> bytes:
    """[set(L), set(L), ...] with L, a list of n ints (2 bytes each), memoised once: each repetition costs 6 bytes."""
    return (b"\x80\x02c__builtin__\nset\nq\x00]q\x01(" + b"K\x01" * n + b"e"
            + b"]q\x02(" + b"h\x00h\x01\x85R" * k + b"e.")


@pytest.mark.timeout(20)
@pytest.mark.parametrize("case", ["range_1", "range_4", "list_21", "list_400"])
def test_memo_shared_set_bomb_is_refused_quickly(ds_root, case):
    import resource
    import time

    kind, k = case.split("_")
    # range_4: 81 bytes -> 2.5 GB before the budget; range is no longer an allowed global at all (S1), so
    # the budget is exercised with a memoised 10**5-element list (200 kB) named k times
    raw = _memo_set_bomb(int(k)) if kind == "range" else _memo_list_set_bomb(int(k))
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    t0 = time.perf_counter()
    with pytest.raises(UnsafePickleError, match="'builtins.range'" if kind == "range" else "set/dict elements"):
        safe_pickle.loads(raw)
    assert time.perf_counter() - t0 < 1.0
    assert resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - rss0 < 100 * 1024  # kB: nothing was built
    _write_pkl(ds_root, None, raw)
    assert any(p.kind == "unsafe_pickle" for p in check_dataset(ds_root, context=1, horizon=1))


@pytest.mark.timeout(20)
def test_memo_shared_array_buffer_is_refused_within_the_budget():
    """One 1 MB buffer memoised once, rebuilt into 80 arrays: 80 MB from a 1 MB file (any number of
    repetitions costs 50 bytes each; the budget for a 1 MB pickle is 64 MB + 8 x 1 MB)."""
    state_bytes = bytes(2**20)
    n = 80
    recon = (b"cnumpy.core.multiarray\n_reconstruct\nq\x00cnumpy\nndarray\nq\x01"
             b"cnumpy\ndtype\nq\x02")
    one_array = (b"h\x00(h\x01K\x00\x85C\x01bt" + b"R"  # _reconstruct(ndarray, (0,), b'b')
                 + b"(K\x01J" + (2**20).to_bytes(4, "little") + b"\x85h\x02(X\x02\x00\x00\x00u1K\x00K\x01tR"
                 + b"(K\x03X\x01\x00\x00\x00|NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00tbK\x00h\x03tb")
    raw = (b"\x80\x02" + recon + b"B" + len(state_bytes).to_bytes(4, "little") + state_bytes + b"q\x03"
           + b"]q\x04(" + one_array * n + b"e.")
    assert len(raw) < 2 * 2**20
    few = raw.replace(one_array * n, one_array * 2)  # the same construction, twice: loads as two arrays
    got = safe_pickle.loads(few)
    assert len(got) == 2 and all(type(a) is np.ndarray and a.shape == (2**20,) and not a.any() for a in got)
    with pytest.raises(UnsafePickleError, match="bytes of arrays"):
        safe_pickle.loads(raw)
    ok = pickle.dumps({"position": np.zeros((5, 2)), "yaw": np.zeros(5)}, protocol=2)
    assert safe_pickle.loads(ok)["position"].shape == (5, 2)  # ordinary arrays are within budget


@pytest.mark.timeout(60)
@pytest.mark.parametrize("number", [100_000, 100_000_000_000])
def test_a_huge_frame_number_is_summarised_not_listed_frame_by_frame(ds_root, number):
    shutil.copy(_jpeg(ds_root, 0), ds_root / "traj_0" / f"{number}.jpg")
    (ds_root / "traj_0" / "traj_data.pkl").unlink()  # without poses the frame count comes from the names
    problems = check_dataset(ds_root, context=1, horizon=1)
    missing = [p for p in problems if p.kind == "missing_frame"]
    assert 1 <= len(missing) <= 25, len(missing)  # was: one Problem per missing frame (10**11 of them)
    assert any(str(number - T) in p.message for p in missing)  # the summary counts them all


@pytest.mark.timeout(20)
def test_a_fifo_named_like_a_frame_or_pose_file_does_not_hang(ds_root):
    import os

    frame = _jpeg(ds_root, 5)
    frame.unlink()
    os.mkfifo(frame)  # was: data check blocked forever opening it
    problems = [p for p in check_dataset(ds_root, context=1, horizon=1) if p.frame == 5]
    assert problems and problems[0].kind == "unreadable_frame" and "FIFO" in problems[0].message
    with pytest.raises(DataError, match="frame 5.*FIFO"):
        GNMDataset(ds_root).frame("traj_0", 5)
    pkl = ds_root / "traj_0" / "traj_data.pkl"
    pkl.unlink()
    os.mkfifo(pkl)
    with pytest.raises(DataError, match="not a regular file"):
        safe_pickle.load(pkl)


def _png_header(width: int, height: int) -> bytes:
    """A PNG that claims width x height 8-bit RGB pixels (IHDR only): PIL refuses it at open()."""
    import struct
    import zlib

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"")) + chunk(b"IEND", b""))


def test_decompression_bomb_frame_is_a_clear_error(ds_root):
    _jpeg(ds_root, 4).write_bytes(_png_header(100_000, 100_000))  # 10**10 pixels claimed
    with pytest.raises(DataError, match="frame 4.*too large"):  # was: a bare DecompressionBombError
        GNMDataset(ds_root).frame("traj_0", 4)
    problems = [p for p in check_dataset(ds_root, context=1, horizon=1) if p.frame == 4]
    assert problems and problems[0].kind == "undecodable_frame"


def test_a_pose_too_large_for_a_float_is_a_clear_error(ds_root):
    pos, yaw = _good_poses()
    rows = pos.tolist()
    rows[2][0] = 10**400  # an int pickle can hold; float(10**400) overflows
    _write_pkl(ds_root, {"position": rows, "yaw": yaw})
    with pytest.raises(DataError, match="too large"):
        GNMDataset(ds_root).poses("traj_0")
    assert any(p.kind == "malformed_pose_file" for p in check_dataset(ds_root, context=1, horizon=1))


def test_check_and_loader_agree_on_zero_padded_frame_names(ds_root):
    shutil.copy(_jpeg(ds_root, 5), ds_root / "traj_0" / "05.jpg")  # beside 5.jpg
    with pytest.raises(DataError, match="05.jpg.*ambiguous"):
        GNMDataset(ds_root).num_frames("traj_0")
    kinds = [(p.kind, p.frame) for p in check_dataset(ds_root, context=1, horizon=1)]
    assert ("ambiguous_frame_name", 5) in kinds  # was: check clean, loader counting T + 1 frames
    _jpeg(ds_root, 5).unlink()  # 05.jpg alone: the reader would look for 5.jpg
    with pytest.raises(DataError, match="05.jpg"):
        GNMDataset(ds_root).num_frames("traj_0")
    assert ("ambiguous_frame_name", 5) in [(p.kind, p.frame) for p in check_dataset(ds_root, context=1, horizon=1)]


def test_non_integral_index_times_are_refused_not_truncated(tmp_path):
    from drnwm.data.layout import load_index

    path = tmp_path / "rollout.pkl"
    path.write_bytes(pickle.dumps([("traj_0", np.float32(10.9), -3, 8)], protocol=4))
    with pytest.raises(DataError, match="10.9.*whole frame"):  # was: read as time 10
        load_index(path)
    path.write_bytes(pickle.dumps([("traj_0", np.float64(11.0), np.int64(-3), 8.0)], protocol=4))
    assert load_index(path) == [("traj_0", 11, -3, 8)]  # whole numbers of any type are fine
    assert all(type(v) is int for v in load_index(path)[0][1:])


@pytest.mark.parametrize("name", ["../other/traj_0", "../../other/traj", "/etc", "a/../../x", "traj_0/../../other"])
def test_trajectory_names_cannot_leave_the_dataset_root(tmp_path, name):
    from drnwm.data.layout import load_index

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=1, length=T, size=(16, 16))
    make_tiny_dataset(tmp_path / "other", n_traj=1, length=T, size=(16, 16))  # readable, but outside
    ds = GNMDataset(root)
    with pytest.raises(DataError, match="outside the dataset root"):
        ds.poses(name)
    with pytest.raises(DataError, match="outside the dataset root"):
        ds.frame(name, 0)
    index = tmp_path / "rollout.pkl"
    index.write_bytes(pickle.dumps([(name, 3, -3, 4)], protocol=4))
    with pytest.raises(DataError, match="outside the dataset root"):
        load_index(index)
    split = root / "splits" / "evil" / "traj_names.txt"
    split.parent.mkdir(parents=True)
    split.write_text(f"traj_0\n{name}\n")
    with pytest.raises(DataError, match="outside the dataset root"):
        ds.trajectories("evil")


@pytest.mark.parametrize("split", ["../x", "../../other/splits/test", "/tmp", "a/b"])
def test_split_names_cannot_leave_the_splits_folder(tmp_path, split):
    from drnwm.rollout.cases import index_rows

    root = tmp_path / "ds"
    make_tiny_dataset(root, n_traj=1, length=20, size=(16, 16), splits={"test": ["traj_0"]})
    outside = tmp_path / "x"
    outside.mkdir()
    (outside / "traj_names.txt").write_text("traj_0\n")  # was: `--split ../x` read this
    ds = GNMDataset(root)
    with pytest.raises(DataError, match="invalid split name"):
        ds.trajectories(split)
    with pytest.raises(DataError, match="invalid split name"):
        index_rows(ds, horizon=4, split=split)


def test_refused_pickle_global_with_ansi_escapes_is_printed_escaped():
    raw = b"c\x1b[2J\x1b[31mevil\nsystem\n(S'x'\ntR."
    with pytest.raises(UnsafePickleError) as e:
        safe_pickle.loads(raw)
    assert "\x1b" not in str(e.value) and "\\x1b[31mevil" in str(e.value)


def test_data_check_prints_markup_in_paths_literally(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("COLUMNS", "400")
    root = tmp_path / "ds[/green]"  # was: rich MarkupError, a bare traceback
    make_tiny_dataset(root, n_traj=1, length=T, size=(16, 16))
    code, out, err = _main_out(monkeypatch, capsys, "data", "check", str(root), "--context", "1", "--horizon", "1")
    assert code == 0 and "ds[/green]" in out and "Traceback" not in err
    fake = root / "[red]FAKE[blink]"
    shutil.copytree(root / "traj_0", fake)
    (fake / "3.jpg").unlink()
    code, out, _ = _main_out(monkeypatch, capsys, "data", "check", str(root), "--context", "1", "--horizon", "1")
    assert code == 1 and "[red]FAKE[blink]" in out  # was: shown as "FAKE"


def test_cli_errors_escape_control_characters(monkeypatch, capsys):
    import drnwm.cli as cli

    def app():
        def run():
            raise DataError("trajectory 'x\x1b[2J\x1b[31mFAKE': missing")
        return run

    monkeypatch.setattr(cli, "build_app", app)
    code, _, err = _main_out(monkeypatch, capsys)
    assert code == 2 and "\x1b[2J" not in err and "\\x1b[2J\\x1b[31mFAKE" in err


def test_regenerating_a_synthetic_dataset_with_fewer_trajectories(tmp_path):
    world = pytest.importorskip("drnwm.synthetic")
    root = tmp_path / "synth"
    world.generate_dataset(root, trajectories=3, frames=6, size=8, seed=0, progress=False)
    (root / ".traj_0001.k1ll3d.tmp").mkdir()  # what a killed generate leaves
    (root / ".traj_0001.k1ll3d.tmp" / "0.jpg").write_bytes(b"partial")
    (root / "notes.txt").write_text("mine")
    world.generate_dataset(root, trajectories=1, frames=6, size=8, seed=1, progress=False)
    assert sorted(p.name for p in root.iterdir() if p.name.startswith(("traj_", ".traj_"))) == ["traj_0000"]
    assert GNMDataset(root).trajectories() == ["traj_0000"]  # was: traj_0001, traj_0002 kept from the old run
    assert (root / "notes.txt").read_text() == "mine"  # nothing that is not a generated trajectory is removed


def test_fid_inception_loads_only_the_shipped_file_unless_trusted(tmp_path, monkeypatch):
    from drnwm.errors import ConfigError
    from drnwm.metrics import perceptual as P

    other = tmp_path / "other.pt"
    torch.jit.save(torch.jit.script(torch.nn.Identity()), str(other))
    with pytest.raises(ConfigError, match="TorchScript is code.*DRNWM_TRUST_FID_INCEPTION"):
        P.InceptionFeatures(other)  # was: torch.jit.load on any path
    monkeypatch.setenv(P.FID_INCEPTION_ENV, str(other))
    with pytest.raises(ConfigError, match="not loaded"):
        P.try_build(P.InceptionFeatures)  # a refusal is not "unavailable": it is reported
    assert P.InceptionFeatures(other, trusted=True).path == other
    monkeypatch.delenv(P.FID_INCEPTION_ENV)
    shipped = P.default_inception_path()
    if shipped is not None and shipped.is_file():
        P.check_trusted_torchscript(shipped)  # the wheel's file passes its hash check


def test_read_only_output_is_a_one_line_error(tmp_path, monkeypatch, capsys):
    import tempfile

    def denied(*a, **k):
        raise PermissionError(13, "Permission denied", k.get("dir"))

    ok = _nwm_file(tmp_path / "ok.pth.tar", _tiny_cdit_state())
    monkeypatch.setattr(tempfile, "mkstemp", denied)  # what a read-only folder does (root ignores chmod)
    code, _, err = _main_out(monkeypatch, capsys, "convert-nwm", str(ok), str(tmp_path / "out"))
    assert code == 2 and "Permission denied" in err and "Traceback" not in err
    monkeypatch.undo()

    def mkdir_denied(self, *a, **k):
        raise PermissionError(13, "Permission denied", str(self))

    monkeypatch.setattr(Path, "mkdir", mkdir_denied)
    code, _, err = _main_out(monkeypatch, capsys, "world", "generate", "--out", str(tmp_path / "ro" / "synth"),
                             "--trajectories", "1", "--frames", "4", "--size", "8")
    assert code == 2 and "Permission denied" in err and "ro" in err


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """A 2-step tiny training run: (config factory, its checkpoint bytes)."""
    from drnwm.train import train

    base = tmp_path_factory.mktemp("resume")
    root = base / "train_ds"
    make_tiny_dataset(root, n_traj=2, length=20, size=(16, 16), splits={"train": ["traj_0", "traj_1"]})
    train(_train_cfg(root, base / "run"))
    return root, (base / "run" / "checkpoint.pt").read_bytes()


@pytest.mark.parametrize("case", ["truncated", "not_a_dict", "no_optim", "ema_list", "step_str", "history_none",
                                  "rng_garbage", "sched_list", "model_values", "optim_garbage"])
def test_broken_checkpoint_on_resume_is_a_clear_error(trained_run, tmp_path, case):
    from drnwm.train import train
    from drnwm.train.checkpoint import FORMAT_VERSION

    root, raw = trained_run
    run = tmp_path / "run"
    run.mkdir()
    ckpt = run / "checkpoint.pt"
    if case == "truncated":
        ckpt.write_bytes(raw[: len(raw) // 2])
    else:
        ck = torch.load(io.BytesIO(raw), weights_only=True)
        if case == "not_a_dict":
            ck = [FORMAT_VERSION]
        elif case == "no_optim":
            del ck["optim"]
        elif case == "ema_list":
            ck["ema"] = list(ck["ema"].values())
        elif case == "step_str":
            ck["step"] = "one"
        elif case == "history_none":
            ck["history"] = None
        elif case == "rng_garbage":
            ck["rng"] = [{"torch": torch.zeros(3), "numpy": 1, "python": None}]
        elif case == "optim_garbage":
            ck["optim"] = {"state": {}, "param_groups": [{"params": [0]}]}
        elif case == "sched_list":
            ck["sched"] = [1, 2]
        else:
            ck["model"] = {k: 1.0 for k in ck["model"]}
        torch.save(ck, ckpt)
    before = ckpt.read_bytes()
    cfg = _train_cfg(root, run, **{"train.steps": 3})
    with pytest.raises(CheckpointError, match="checkpoint.pt"):
        train(cfg, resume=True)
    assert ckpt.read_bytes() == before  # the broken checkpoint is kept as it was


@pytest.mark.parametrize("args, match", [(["--horizon", "0"], "at least one frame"),
                                         (["--horizon", "-3"], "at least one frame"),
                                         (["--horizon", "0s"], "at least one frame"),
                                         (["--horizon", "8", "--mode", "ar", "--step", "100"], "longer than the horizon")])
def test_rollout_options_that_generate_nothing_exit_2(tmp_path, monkeypatch, capsys, args, match):
    world = pytest.importorskip("drnwm.synthetic")
    root = tmp_path / "synth"
    world.generate_dataset(root, trajectories=2, frames=24, size=8, seed=0, test_fraction=0.5, progress=False)
    code, _, err = _main_out(monkeypatch, capsys, "rollout", "--checkpoint", "oracle", "--data", str(root),
                             "--out", str(tmp_path / "out"), *args)
    assert code == 2 and match in err and "Traceback" not in err  # was: IndexError / RuntimeError tracebacks
    assert not (tmp_path / "out").exists()


def test_checkpoint_and_dataset_image_size_mismatch_exits_2(tmp_path, monkeypatch, capsys):
    world = pytest.importorskip("drnwm.synthetic")
    ckpt = Path(__file__).parents[1] / "src" / "drnwm" / "assets" / "checkpoints" / "synthetic-base-cdit"  # 64 px
    if not (ckpt / "model.safetensors").is_file():
        pytest.skip("shipped checkpoint not present")
    for size, want in ((8, 2), (64, 0)):
        root = tmp_path / f"synth{size}"
        world.generate_dataset(root, trajectories=2, frames=24, size=size, seed=0, test_fraction=0.5, progress=False)
        code, _, err = _main_out(monkeypatch, capsys, "rollout", "--checkpoint", str(ckpt), "--data", str(root),
                                 "--out", str(tmp_path / f"out{size}"), "--horizon", "2", "--steps", "1",
                                 "--mode", "ar", "--spacing-override", "0.137")
        assert code == want, err
        if want:  # was: RuntimeError (tensor sizes) from inside the model
            assert "latents" in err and "image size" in err and "Traceback" not in err


# ---- found in this pass beyond the issue's list
def test_deeply_nested_json_is_a_clear_error(ds_root, saved_model, tmp_path):
    from drnwm.models.checkpoint import from_pretrained

    deep = "[" * 100_000 + "]" * 100_000  # was: a bare RecursionError from json
    (ds_root / "camera.json").write_text(deep)
    with pytest.raises(DataError, match=r"camera\.json.*nested too deeply"):
        GNMDataset(ds_root)
    assert any(p.kind == "bad_camera_json" for p in check_dataset(ds_root, context=1, horizon=1))
    d = tmp_path / "m"
    shutil.copytree(saved_model[0], d)
    (d / "config.json").write_text(deep)
    with pytest.raises(CheckpointError, match=r"config\.json.*nested too deeply"):
        from_pretrained(d)


def test_config_json_with_a_nonpositive_size_is_refused(saved_model, tmp_path):
    from drnwm.models.checkpoint import from_pretrained

    d = tmp_path / "m"
    shutil.copytree(saved_model[0], d)
    cfg = json.loads((d / "config.json").read_text())
    cfg["model"]["depth"] = -5
    (d / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="invalid model description.*depth -5"):
        from_pretrained(d)


def test_special_files_named_like_dataset_files_are_not_read(ds_root):
    import os

    frame = _jpeg(ds_root, 2)
    frame.unlink()
    frame.symlink_to("/dev/zero")  # endless bytes through a symlink
    with pytest.raises(DataError, match="not a regular file"):
        GNMDataset(ds_root).frame("traj_0", 2)
    pkl = ds_root / "traj_0" / "traj_data.pkl"
    pkl.unlink()
    os.mkfifo(pkl)
    problems = {p.kind: p.message for p in check_dataset(ds_root, context=1, horizon=1)}
    assert "not a regular file" in problems.get("malformed_pose_file", "")  # not "does not exist"
    assert "not a regular file" in problems.get("unreadable_frame", "")


def test_atomic_writes_respect_the_umask(tmp_path):
    """Checkpoints, caches and reports get 0666 & ~umask like a plain open() (mkstemp alone gives 0600)."""
    import os
    import stat

    from drnwm.utils.io import atomic_write_text

    old = os.umask(0o027)
    try:
        atomic_write_text(tmp_path / "a.json", "{}")
        plain = tmp_path / "b.json"
        plain.write_text("{}")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == stat.S_IMODE(plain.stat().st_mode) == 0o640
