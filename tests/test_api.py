"""The Python API for notebooks (issue 15): the README's example runs as written; drnwm.load /
predict / rollout take the frame forms people hold and return uint8 frames; drnwm.metrics on arrays."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch

import drnwm

README = Path(__file__).resolve().parents[1] / "README.md"
pytest.importorskip("drnwm.synthetic")


def test_readme_python_example_runs_as_written(tmp_path, monkeypatch, capsys):
    text = README.read_text()
    section = text[text.index("## Python API"):]
    code = re.search(r"```python\n(.*?)```", section, re.S).group(1)
    assert len(code.strip().splitlines()) <= 11
    monkeypatch.chdir(tmp_path)
    scope: dict = {}
    exec(compile(code, "README.md", "exec"), scope)  # noqa: S102 - the README's own code
    for name, shape in (("ahead", (64, 64, 3)), ("pred", (8, 64, 64, 3)), ("true", (8, 64, 64, 3))):
        assert scope[name].shape == shape and scope[name].dtype == np.uint8, name
    printed = capsys.readouterr().out
    assert printed.strip()
    # the oracle is the truth: its rollout along the recorded path reproduces the dataset frames
    ctx, poses = drnwm.frames("api-demo", "traj_0000", range(12))
    from drnwm.geometry.se2 import relative_pose

    steps = relative_pose(torch.as_tensor(poses[3:-1]), torch.as_tensor(poses[4:])).numpy()
    again = scope["oracle"].rollout(ctx[:4], steps, units="metric", poses=poses[:4])
    assert np.abs(again.astype(int) - ctx[4:].astype(int)).mean() < 3  # JPEG loss only


def test_predict_accepts_arrays_pil_and_tensors_and_is_deterministic(tmp_path):
    from PIL import Image

    from drnwm.synthetic import generate_dataset

    generate_dataset(tmp_path / "d", trajectories=2, frames=12, size=8, seed=0, test_fraction=0.5, progress=False)
    oracle = drnwm.load("oracle", data=tmp_path / "d")
    copy = drnwm.load("copy-last", data=tmp_path / "d")
    ctx, poses = drnwm.frames(tmp_path / "d", "traj_0000", [0, 1, 2, 3])
    as_pil = [Image.fromarray(f) for f in ctx]
    as_tensor = torch.from_numpy(ctx).permute(0, 3, 1, 2).float() / 127.5 - 1
    outs = [oracle.predict(c, (0.3, 0.0, 0.1), units="metric", poses=poses) for c in (ctx, as_pil, as_tensor)]
    assert all(np.array_equal(outs[0], o) for o in outs)
    assert np.array_equal(copy.predict(ctx, (0.0, 0.0, 0.0)), ctx[-1])  # copy-last repeats the last frame
    # NWM units: the normalised action of a 0.3 m move equals the metric one
    from drnwm.data.actions import nwm_action

    a = nwm_action(torch.tensor([0.3, 0.0, 0.1], dtype=torch.float64), oracle.spacing).tolist()
    assert np.array_equal(oracle.predict(ctx, a, poses=poses), outs[0])
    from drnwm.errors import ConfigError

    with pytest.raises(ConfigError, match="uint8"):
        oracle.predict(ctx.astype(np.float32), (0, 0, 0), poses=poses)
    with pytest.raises(ConfigError, match="oracle"):
        drnwm.load("oracle")


def test_metrics_on_arrays():
    a = np.zeros((2, 8, 8, 3), np.uint8)
    b = a.copy()
    b[0] = 255
    p = drnwm.metrics.psnr(b, a)
    assert p.shape == (2,) and p[0] == pytest.approx(0.0, abs=1e-4) and p[1] == 50.0  # capped at 50 dB
    assert isinstance(drnwm.metrics.ssim(a[0], a[0]), float) and drnwm.metrics.mse(a[0], b[0]) == pytest.approx(4.0)


def test_checkpoint_names_resolve_the_same_for_the_api_and_every_command():
    """A shipped checkpoint's name is accepted wherever a checkpoint is (one resolver, used by
    `drnwm.load` and by `load_world_model` behind every --checkpoint); a misspelt one is a one-line
    error that names the closest shipped name and lists them."""
    from drnwm.errors import ConfigError
    from drnwm.rollout.factory import resolve_checkpoint, shipped_checkpoints

    shipped = shipped_checkpoints()
    if not shipped:
        pytest.skip("no shipped checkpoints in this build")
    name = sorted(shipped)[0]
    assert resolve_checkpoint(name) == shipped[name]
    assert resolve_checkpoint("oracle") == "oracle"
    with pytest.raises(ConfigError, match=rf"did you mean '{name}'\?.*shipped: .*{name}"):
        resolve_checkpoint(name[:-1] + "x")
