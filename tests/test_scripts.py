"""The analysis scripts in scripts/ still run against the current package (smoke test on a tiny
world with random-weight checkpoints)."""

from __future__ import annotations

import runpy
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]


def test_anchor_use_script_runs(tmp_path, monkeypatch, capsys):
    world = pytest.importorskip("drnwm.synthetic")
    from drnwm.models import ACDiT, ACDiTConfig, CDiT, cdit_config, save_pretrained

    data = tmp_path / "world"
    world.generate_dataset(data, trajectories=2, frames=40, size=16, seed=0, test_fraction=0.5, progress=False)
    cfg = cdit_config("CDiT-micro", input_size=16, in_channels=3, patch_size=4)
    extra = {"tokenizer": {"name": "pixel"}, "dataset": {"image_size": 16}}
    torch.manual_seed(0)
    save_pretrained(CDiT(cfg), tmp_path / "cdit", extra)
    save_pretrained(ACDiT(ACDiTConfig(cdit=cfg)), tmp_path / "acdit", extra)
    monkeypatch.setattr(sys, "argv", ["anchor_use.py", "--data", str(data), "--acdit", str(tmp_path / "acdit"),
                                      "--cdit", str(tmp_path / "cdit"), "--samples", "4", "--cross-attention"])
    runpy.run_path(str(ROOT / "scripts" / "anchor_use.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "acdit (swapped anchor)" in out and "paired: acdit (no future anchor) minus anchor" in out
    assert "paired: acdit (past cross-attention off) minus anchor" in out and "acdit (masks all open)" in out
    assert "PA: attention on the keys its mask forbids" in out
    # the masks' density script reads the same checkpoint's mask settings and token grid
    monkeypatch.setattr(sys, "argv", ["mask_density.py", "--data", str(data), "--checkpoint", str(tmp_path / "acdit"),
                                      "--trajectories", "1", "--chunk-stride", "16"])
    runpy.run_path(str(ROOT / "scripts" / "mask_density.py"), run_name="__main__")
    out = capsys.readouterr().out
    assert "grid 4 x 4" in out and "exact (privileged):" in out and "masked-out entries M_past" in out


def test_frame_stats_reads_saved_frames(tmp_path, monkeypatch, capsys):
    """scripts/frame_stats.py on two frame files in `drnwm eval --save-frames`' layout."""
    import numpy as np

    rng = np.random.default_rng(0)
    gt = rng.integers(0, 256, (3, 2, 16, 16, 3), dtype=np.uint8)
    common = dict(gt=gt, obs=gt[:, 0], horizons=np.array([1.0, 2.0]), seeds=np.array([0]),
                  traj=np.array(["a", "b", "c"]), time=np.array([0, 1, 2]))
    np.savez(tmp_path / "a.npz", pred=gt[None].copy(), **common)  # a perfect "model"
    np.savez(tmp_path / "b.npz", pred=rng.integers(0, 256, (1, 3, 2, 16, 16, 3), dtype=np.uint8), **common)
    monkeypatch.setattr(sys, "argv", ["frame_stats.py", str(tmp_path / "a.npz"), str(tmp_path / "b.npz"),
                                      "--names", "perfect,noise", "--blur", "1"])
    runpy.run_path(str(ROOT / "scripts" / "frame_stats.py"), run_name="__main__")
    out = capsys.readouterr().out
    perfect = [ln for ln in out.splitlines() if ln.strip().startswith("perfect")]
    assert len(perfect) == 2 and all("KID 0.0000" in ln and "colour shift   0.0" in ln for ln in perfect)
    assert "true, blurred sigma 1 px" in out and "noise" in out


def test_frame_stats_scores_the_tokenizer_ceiling_and_draws_a_strip(tmp_path, monkeypatch, capsys):
    """--tokenizer adds the true frames through an autoencoder (the oracle row) at every horizon;
    --strip draws one case (truth, reconstruction, each run) and --strip-only stops there."""
    import numpy as np

    from drnwm.data.testing import make_tiny_dataset
    from drnwm.tokenizers.train import train_autoencoder

    data = tmp_path / "data"
    make_tiny_dataset(data, n_traj=2, length=6, size=(16, 16),
                      splits={"train": ["traj_0"], "val": ["traj_1"], "test": ["traj_1"]})
    train_autoencoder(data, tmp_path / "ae", steps=2, batch_size=4, lr=3e-3, latent_channels=4, widths=(16, 16),
                      space_to_depth=2, progress=False, log=lambda *_: None)
    rng = np.random.default_rng(0)
    gt = rng.integers(0, 256, (3, 2, 16, 16, 3), dtype=np.uint8)
    np.savez(tmp_path / "a.npz", pred=gt[None].copy(), gt=gt, obs=gt[:, 0], horizons=np.array([1.0, 2.0]),
             seeds=np.array([0]), traj=np.array(["a", "b", "c"]), time=np.array([0, 1, 2]))
    script = str(ROOT / "scripts" / "frame_stats.py")
    base = ["frame_stats.py", str(tmp_path / "a.npz"), "--tokenizer", str(tmp_path / "ae")]
    monkeypatch.setattr(sys, "argv", base + ["--strip", str(tmp_path / "strip.png"), "--strip-case", "2"])
    runpy.run_path(script, run_name="__main__")
    out = capsys.readouterr().out
    oracle = [ln for ln in out.splitlines() if "through the tokenizer (oracle)" in ln]
    # a 2-step autoencoder does not reproduce random frames: its row is far from the truth's KID 0
    assert len(oracle) == 2 and all("KID 0.0000" not in ln for ln in oracle)
    assert (tmp_path / "strip.png").stat().st_size > 0
    monkeypatch.setattr(sys, "argv", base + ["--strip", str(tmp_path / "s2.png"), "--strip-only"])
    runpy.run_path(script, run_name="__main__")
    out = capsys.readouterr().out
    assert (tmp_path / "s2.png").is_file() and "Laplacian" not in out
    monkeypatch.setattr(sys, "argv", base + ["--strip", str(tmp_path / "s3.png"), "--strip-case", "3"])
    with pytest.raises(SystemExit, match="cases 0..2"):
        runpy.run_path(script, run_name="__main__")


def test_conditioning_probe_compares_two_runs_sample_for_sample(tmp_path, monkeypatch, capsys):
    """--compare pairs two checkpoints on the same held-out samples and noise: a run compared with
    itself differs by exactly 0 and wins no sample; a different run gives a non-zero difference."""
    from test_train_common import tiny_dataset, tiny_overrides

    from drnwm.train import load_config, train

    data = tiny_dataset(tmp_path / "ds")
    for name, seed in (("a", 0), ("b", 1)):
        train(load_config(None, tiny_overrides(data, tmp_path / name, **{"train.steps": 2, "train.seed": seed})))
    a, b = str(tmp_path / "a" / "checkpoint.pt"), str(tmp_path / "b" / "checkpoint.pt")
    script = str(ROOT / "scripts" / "conditioning_probe.py")
    monkeypatch.setattr(sys, "argv", ["conditioning_probe.py", a, "--compare", a, "--n", "12"])
    runpy.run_path(script, run_name="__main__")
    same = [line for line in capsys.readouterr().out.splitlines() if line.startswith("ema - other ema")]
    assert len(same) == 1 and "= +0.0000 [+0.0000, +0.0000] (+0.0%), ema better on 0/12" in same[0]
    monkeypatch.setattr(sys, "argv", ["conditioning_probe.py", a, "--compare", b, "--n", "12"])
    runpy.run_path(script, run_name="__main__")
    diff_out = capsys.readouterr().out.splitlines()
    diff = [line for line in diff_out if line.startswith("model - other model")]
    assert len(diff) == 1 and "= +0.0000 [" not in diff[0]
    # another timestep range: probed and said; a malformed one is refused before anything loads
    monkeypatch.setattr(sys, "argv", ["conditioning_probe.py", a, "--n", "12", "--t-range", "0,250"])
    runpy.run_path(script, run_name="__main__")
    assert "x0-MSE at t in [0, 250)" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["conditioning_probe.py", a, "--t-range", "250,0"])
    with pytest.raises(SystemExit, match="--t-range"):
        runpy.run_path(script, run_name="__main__")
    # short forward goals only (--offsets): other samples than the recipe's, said in the header
    recipe_line = [line for line in diff_out if line.startswith("ema ")]
    monkeypatch.setattr(sys, "argv", ["conditioning_probe.py", a, "--n", "12", "--offsets", "1-4"])
    runpy.run_path(script, run_name="__main__")
    out = capsys.readouterr().out
    assert "goals 1-4 frames ahead" in out
    assert [line for line in out.splitlines() if line.startswith("ema ")] != recipe_line
    monkeypatch.setattr(sys, "argv", ["conditioning_probe.py", a, "--offsets", "4-1"])
    with pytest.raises(SystemExit, match="--offsets"):
        runpy.run_path(script, run_name="__main__")


def test_mask_gating_probe_share_ci_resamples_whole_trajectories():
    """The probe's CI of the ungated share resamples trajectories: identical trajectories give a
    zero-width interval at their share; trajectories that disagree give an interval around the
    pooled share that is wider than with the same triplets spread over more trajectories."""
    probe = runpy.run_path(str(ROOT / "scripts" / "mask_gating_probe.py"))
    ci = probe["ungated_share_ci"]
    assert ci([(10, 3)] * 8) == (0.3, 0.3)
    lo, hi = ci([(10, 0), (10, 10)] * 2)
    assert 0.0 <= lo < 0.5 < hi <= 1.0
    lo_many, hi_many = ci([(10, 0), (10, 10)] * 20)
    assert hi_many - lo_many < hi - lo


def test_mask_gating_probe_compares_two_runs_trajectory_for_trajectory(tmp_path, monkeypatch, capsys):
    """--compare pairs two --json files by trajectory: a run against itself differs by exactly 0;
    a run that opens 2 more triplets on one of two trajectories gains 2 / 20 of the pooled share;
    runs of different chunkings and unreadable files are refused with the reason."""
    import json

    probe = runpy.run_path(str(ROOT / "scripts" / "mask_gating_probe.py"))
    same = probe["paired_share_difference"]({"t0": (10, 3), "t1": (10, 5)}, {"t0": (10, 3), "t1": (10, 5)})
    assert same["diff"] == 0.0 and same["ci"] == (0.0, 0.0) and same["b_more"] == same["b_fewer"] == 0
    d = probe["paired_share_difference"]({"t0": (10, 3), "t1": (10, 5)}, {"t0": (10, 5), "t1": (10, 5), "t9": (4, 4)})
    assert d["trajectories"] == 2 and abs(d["diff"] - 0.1) < 1e-12 and (d["b_more"], d["b_fewer"]) == (1, 0)
    assert d["ci"][0] >= 0.0 and d["ci"][1] <= 0.2 + 1e-12
    with pytest.raises(SystemExit, match="t0 has 10 triplets"):
        probe["paired_share_difference"]({"t0": (10, 3)}, {"t0": (12, 3)})

    def run_json(path, counts):
        src = {"poses": {"per_trajectory_triplets_ungated": counts}}
        path.write_text(json.dumps({"splits": {"test": {"sources": src}}}))
        return str(path)

    a = run_json(tmp_path / "a.json", {"t0": [10, 3], "t1": [10, 5]})
    b = run_json(tmp_path / "b.json", {"t0": [10, 5], "t1": [10, 5]})
    script = str(ROOT / "scripts" / "mask_gating_probe.py")
    monkeypatch.setattr(sys, "argv", ["mask_gating_probe.py", "--compare", a, b])
    runpy.run_path(script, run_name="__main__")
    assert "[test] poses: ungated 40.0 % -> 50.0 %, B - A +10.0 points" in capsys.readouterr().out
    monkeypatch.setattr(sys, "argv", ["mask_gating_probe.py", "--compare", a, str(tmp_path / "missing.json")])
    with pytest.raises(SystemExit, match="missing.json is not a --json file"):
        runpy.run_path(script, run_name="__main__")


def test_mask_gating_probe_oracle_row_opens_the_gate(tmp_path, monkeypatch):
    """The probe's upper-bound row (exact correspondences from the world's depth, through the same
    chunk-mask builder as training) runs, and on true geometry opens at least as many triplets as
    KLT matching does on the same frames."""
    import json

    monkeypatch.setattr(sys, "argv", ["mask_gating_probe.py", "--trajectories", "2", "--frames", "16", "--size", "32",
                                      "--profile", "arcs", "--test-fraction", "0.5", "--matcher", "klt",
                                      "--upscale", "2", "--oracle", "--json", str(tmp_path / "out.json")])
    runpy.run_path(str(ROOT / "scripts" / "mask_gating_probe.py"), run_name="__main__")
    out = json.loads((tmp_path / "out.json").read_text())
    for split in out["splits"].values():
        poses, oracle = split["sources"]["poses"], split["sources"]["oracle"]
        assert oracle["triplets"] == poses["triplets"] > 0
        assert oracle["ungated"] >= poses["ungated"]
