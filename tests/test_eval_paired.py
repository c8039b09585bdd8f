"""Paired statistics (bootstrap CI, win rate), KID, the Inception feature distance and the dense
flow metric, on hand-made numbers and a tiny synthetic world; and their wiring into `drnwm eval`."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from drnwm.metrics.stats import case_means, ci_excludes_zero, paired_difference, relative_reduction_ci, win_rate


# --------------------------------------------------------------------------- statistics


def test_bootstrap_ci_covers_a_known_difference_and_excludes_zero():
    rng = np.random.default_rng(1)
    base = rng.normal(20.0, 3.0, size=(60, 1))  # case difficulty, shared by both sides (the pairing)
    a = base + 0.5 + rng.normal(0, 0.3, size=(60, 3))  # 3 seeds per case
    b = base + rng.normal(0, 0.3, size=(60, 1))
    pd = paired_difference(a, b, lower_is_better=False)
    assert pd["ci_low"] < 0.5 < pd["ci_high"] and ci_excludes_zero(pd)
    assert pd["n_cases"] == 60 and pd["diff"] == pytest.approx(0.5, abs=0.15)
    assert pd["win_rate"] > 0.8
    # unpaired, the case spread (sd 3) would swamp a 0.5 difference; paired it does not
    assert pd["ci_high"] - pd["ci_low"] < 0.4
    assert paired_difference(a, b, False) == pd  # seeded: the same interval every time
    same = paired_difference(base + rng.normal(0, 0.3, (60, 3)), b, False)
    assert same["ci_low"] < 0 < same["ci_high"] and not ci_excludes_zero(same)


def test_relative_reduction_ci_covers_a_known_share_of_the_error():
    """b removes 5 % of a's error on every case, up to noise: the value is 1 - mean(b) / mean(a), the
    paired CI covers 5 % and excludes 0; with no reduction the CI includes 0; seeded."""
    rng = np.random.default_rng(2)
    a = rng.uniform(0.1, 0.3, size=96)  # per-chunk errors, widely spread
    b = a * (0.95 + rng.normal(0, 0.02, size=96))
    value, lo, hi = relative_reduction_ci(a, b)
    assert value == pytest.approx(1 - b.mean() / a.mean())
    assert lo < 0.05 < hi and lo > 0 and hi - lo < 0.02  # paired: the spread of a does not widen it
    assert relative_reduction_ci(a, b) == (value, lo, hi)
    _, lo0, hi0 = relative_reduction_ci(a, a * (1 + rng.normal(0, 0.02, size=96)))
    assert lo0 < 0 < hi0
    assert all(math.isnan(x) for x in relative_reduction_ci([0.2], [0.1])[1:])


def test_win_rate_and_seed_averaging_on_hand_made_numbers():
    a, b = [1.0, 2.0, 3.0, 4.0], [2.0, 2.0, 1.0, 0.0]
    hi = win_rate(a, b, lower_is_better=False)
    assert (hi["wins"], hi["ties"], hi["losses"]) == (2, 1, 1) and hi["win_rate"] == pytest.approx(0.625)
    assert win_rate(a, b, lower_is_better=True)["win_rate"] == pytest.approx(0.375)
    # seeds are averaged within a case first: case 0 = mean(1, 3) = 2 > 1, case 1 = 0 < 1
    assert win_rate([[1.0, 3.0], [0.0, 0.0]], [1.0, 1.0], False)["win_rate"] == pytest.approx(0.5)
    np.testing.assert_allclose(case_means([[1.0, np.nan], [2.0, 4.0]]), [1.0, 3.0])
    pd = paired_difference([1.0, np.nan, 3.0, 5.0], [0.0, 1.0, 1.0, 1.0], False)
    assert pd["n_cases"] == 3 and pd["diff"] == pytest.approx(7 / 3)  # the NaN case is dropped
    with pytest.raises(ValueError, match="same cases"):
        paired_difference([1.0, 2.0], [1.0, 2.0, 3.0], False)
    const = paired_difference([2.0] * 10, [1.0] * 10, False)
    assert const["ci_low"] == const["ci_high"] == 1.0


def test_no_ci_over_too_few_cases():
    """Under MIN_CI_CASES usable cases (e.g. GT-RE defined on 2 of 50) the difference and the win rate
    are given but no CI, and the table says why instead of starring an interval over 2 cases."""
    from drnwm.metrics.stats import MIN_CI_CASES, fmt_paired

    few = paired_difference([5.0, 6.0] + [np.nan] * 48, [1.0, 1.5] + [2.0] * 48, lower_is_better=True)
    assert few["n_cases"] == 2 and few["diff"] == pytest.approx(4.25)
    assert math.isnan(few["ci_low"]) and math.isnan(few["ci_high"]) and not ci_excludes_zero(few)
    assert fmt_paired(few, 2) == ("+4.25 (no CI: 2 cases)", "0% (0/2)")
    rng = np.random.default_rng(0)
    enough = paired_difference(rng.normal(1, 0.1, MIN_CI_CASES), np.zeros(MIN_CI_CASES), False)
    assert ci_excludes_zero(enough) and fmt_paired(enough, 2)[0].endswith("]*")


# --------------------------------------------------------------------------- KID / Inception


def test_kid_is_zero_for_a_set_with_itself_and_rises_with_noise():
    from drnwm.metrics.perceptual import kernel_inception_distance as kid

    rng = np.random.default_rng(0)
    x, y = rng.normal(size=(200, 64)), rng.normal(size=(200, 64))
    assert kid(x, x)["kid"] == pytest.approx(0.0, abs=1e-12)
    assert abs(kid(x, y)["kid"]) < 0.01  # independent samples of one distribution
    vals = [kid(x, x + s * rng.normal(size=x.shape))["kid"] for s in (0.3, 1.0, 2.0)]
    assert vals[0] < vals[1] < vals[2] and vals[1] > 0.02
    assert kid(x, y + 1.0)["kid"] > 1.0  # a shifted distribution
    sub = kid(rng.normal(size=(300, 64)), rng.normal(size=(300, 64)), subset_size=100, n_subsets=10)
    assert sub["n_subsets"] == 10 and sub["subset_size"] == 100 and math.isfinite(sub["kid_subset_std"])
    assert kid(x, y[:150])["paired"] is False


@pytest.fixture(scope="module")
def inception():
    from drnwm.metrics.perceptual import InceptionFeatures

    return InceptionFeatures()


def test_inception_feature_distance_zero_for_identical_frames_grows_with_noise_and_blur(inception):
    import torchvision.transforms.functional as TF

    from drnwm.metrics.perceptual import feature_distance, map_distance

    g = torch.Generator().manual_seed(0)
    # blocky random textures (sharp edges, like the synthetic world's tiles)
    x = torch.nn.functional.interpolate(torch.rand(3, 3, 8, 8, generator=g) * 2 - 1, size=(32, 32), mode="nearest")
    f = inception.extract(x)
    assert f["pool"].shape == (3, 2048) and tuple(f["mixed_7"].shape) == (3, 768, 17, 17)
    np.testing.assert_allclose(inception(x), f["pool"], rtol=1e-5, atol=1e-6)  # same pool3 as FID's
    d = {}
    for name, y in (("same", x.clone()), ("noise_small", x + 0.05 * torch.randn(x.shape, generator=g)),
                    ("noise_big", x + 0.3 * torch.randn(x.shape, generator=g)), ("blur", TF.gaussian_blur(x, [7, 7], [2.0, 2.0]))):
        fy = inception.extract(y.clamp(-1, 1))
        d[name] = (feature_distance(fy["pool"], f["pool"]).mean(), map_distance(fy["mixed_7"], f["mixed_7"]).mean())
    assert d["same"][0] == pytest.approx(0.0, abs=1e-6) and d["same"][1] == pytest.approx(0.0, abs=1e-3)
    for i in (0, 1):
        assert 0 < d["noise_small"][i] < d["noise_big"][i]
        assert d["blur"][i] > d["noise_small"][i]


# --------------------------------------------------------------------------- dense flow


@pytest.fixture(scope="module")
def flow_pairs(tmp_path_factory):
    """(rgb_ref, depth_ref, pose_ref, rgb_tgt, depth_tgt, pose_tgt, camera) for smooth commanded
    motions (0.3 m forward, +-0.08 rad: a few px per frame, as in a 1 s step of a smooth profile)
    from the start poses of a tiny world's trajectories; rendered, so independent of the motion profile."""
    from drnwm.data.gnm import GNMDataset
    from drnwm.synthetic import World, generate_dataset

    root = tmp_path_factory.mktemp("flowworld") / "data"
    generate_dataset(root, trajectories=3, frames=12, size=64, seed=3, test_fraction=0.34, progress=False)
    ds, world = GNMDataset(root), World.load(root)
    pairs = []
    for traj in ds.trajectories():
        for t, dyaw in ((0, 0.08), (6, -0.08), (11, 0.0)):
            p0 = ds.poses(traj)[t].double()
            p1 = p0 + torch.tensor([0.3 * math.cos(float(p0[2])), 0.3 * math.sin(float(p0[2])), dyaw],
                                   dtype=torch.float64)
            rgb0, d0 = world.render(p0.numpy(), ds.camera)
            rgb1, d1 = world.render(p1.numpy(), ds.camera)
            pairs.append((rgb0, d0, p0, rgb1, d1, p1, ds.camera))
    return pairs


def test_exact_flow_warps_the_true_target_onto_the_reference(flow_pairs):
    import cv2

    from drnwm.eval.flow import exact_flow

    rgb0, d0, p0, rgb1, d1, p1, camera = flow_pairs[0]
    zero, ok0 = exact_flow(d0, p0, p0, camera, d0)
    assert np.abs(zero).max() < 1e-9 and ok0.sum() == np.isfinite(d0).sum()
    flow, ok = exact_flow(d0, p0, p1, camera, d1)
    assert ok.sum() > 200 and np.linalg.norm(flow[ok], axis=-1).mean() > 1.0
    h, w = d0.shape
    mx = (np.arange(w)[None, :] + flow[..., 0]).astype(np.float32)
    my = (np.arange(h)[:, None] + flow[..., 1]).astype(np.float32)
    warped = cv2.remap(rgb1.astype(np.float32), mx, my, cv2.INTER_LINEAR)
    err_warp = np.abs(warped - rgb0.astype(np.float32)).mean(-1)[ok].mean()
    err_none = np.abs(rgb1.astype(np.float32) - rgb0.astype(np.float32)).mean(-1)[ok].mean()
    assert err_warp < 0.5 * err_none


def test_flow_error_of_the_true_frame_is_clearly_below_copy_last(flow_pairs):
    from drnwm.eval.flow import flow_error
    from drnwm.utils.images import from_uint8

    oracle, copy = [], []
    for rgb0, d0, p0, rgb1, d1, p1, camera in flow_pairs:
        ref, tgt = from_uint8(rgb0), from_uint8(rgb1)
        o = flow_error(ref, tgt, d0, p0, p1, camera, d1)
        c = flow_error(ref, ref.clone(), d0, p0, p1, camera, d1)
        assert c["flow_epe"] == pytest.approx(c["exact_mag"], abs=0.05)  # copy: flow ~0
        if math.isfinite(o["flow_epe"]):
            oracle.append(o["flow_epe"])
            copy.append(c["flow_epe"])
    assert len(oracle) >= 6
    print(f"flow EPE: true frame {np.mean(oracle):.2f} px, copy-last {np.mean(copy):.2f} px")
    assert np.mean(oracle) < 0.6 * np.mean(copy)
    assert np.mean(np.array(oracle) < np.array(copy)) >= 0.75


# --------------------------------------------------------------------------- wiring into drnwm eval


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory):
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("pairedworld") / "data"
    generate_dataset(root, trajectories=8, frames=80, size=48, seed=0, test_fraction=0.75, progress=False,
                     profile="arcs")  # the estimator works on arcs (docs/eval.md); in-place turns defeat it
    return root


class _DarkeningTokenizer:
    """A lossy stand-in tokenizer: decode(encode(x)) = x / 2 (so its round trip is visible)."""

    name = "halve"

    def encode(self, x):
        return x / 2

    def decode(self, z):
        return z


def test_eval_time_protocol_scores_copy_last_and_oracle_with_paired_cis(world_dir, tmp_path):
    from drnwm.metrics.perceptual import psnr
    from drnwm.eval.report import build_report
    from drnwm.eval.config import EvalConfig
    from drnwm.eval.metric_set import MetricSet
    from drnwm.eval.runner import run_eval
    from drnwm.rollout.oracle import OracleWorldModel

    metrics = MetricSet()
    common = dict(data=str(world_dir), seeds=[0, 1], horizons=[1], protocols=["time"], cases=10, geometric=False,
                  progress=False, bootstrap=500)
    res = run_eval(EvalConfig(checkpoint="oracle", out=str(tmp_path / "o"), name="oracle", **common), metrics)
    sec = res["protocols"]["time"]
    assert len(sec["cases"]) == 10 and len(sec["per_case"]["1"]["psnr"]) == 10
    assert len(sec["per_case"]["1"]["psnr"][0]) == 2  # cases x seeds
    refs = sec["references"]
    assert set(refs) == {"copy_last", "oracle"}
    p = sec["paired"]["copy_last"]["1"]
    assert p["psnr"]["ci_low"] > 0 and p["psnr"]["win_rate"] == 1.0
    assert p["incep_pool"]["diff"] < 0 and p["incep_mixed"]["diff"] < 0
    assert p["flow_epe"]["diff"] < 0  # the true frame's flow is closer to the exact flow than no motion
    assert refs["oracle"]["geometric"]["1"]["flow_epe"]["mean"] < refs["copy_last"]["geometric"]["1"]["flow_epe"]["mean"]
    assert "kid" in sec["perceptual"]["1"] and "too few samples" in sec["perceptual"]["1"]["fid"]["warning"]
    assert "fid" not in p and "kid" not in p  # set metrics: no paired CI
    saved = json.loads((tmp_path / "o" / "results.json").read_text())
    assert saved["psnr_cap_db"] == 50.0 and "paired" in saved["protocols"]["time"]

    # copy-last goes through the model's tokenizer
    wm = OracleWorldModel.from_dir(world_dir)
    wm.tokenizer = _DarkeningTokenizer()
    dark = run_eval(EvalConfig(checkpoint="oracle", out=str(tmp_path / "d"), name="dark", **common), metrics,
                    world_model=wm)
    from drnwm.data.gnm import GNMDataset
    from drnwm.rollout.cases import load_cases

    cases = load_cases(GNMDataset(world_dir), 4, num_context=4, index="time")[:10]
    want = psnr(torch.stack([c.context[-1] for c in cases]) / 2, torch.stack([c.gt_frames[3] for c in cases]))
    got = dark["protocols"]["time"]["references"]["copy_last"]["per_case"]["1"]["psnr"]
    np.testing.assert_allclose([v[0] for v in got], want.numpy(), rtol=1e-5)
    assert "tokenizer (halve" in dark["protocols"]["time"]["references"]["copy_last"]["note"]

    # report: the vs-copy-last table, and compare's paired columns (same cases)
    copy = run_eval(EvalConfig(checkpoint="copy-last", out=str(tmp_path / "c"), name="copy", **common), metrics)
    rep = build_report([copy, res], tmp_path / "rep")
    md = rep["markdown"].read_text()
    assert "vs copy-last (time protocol)" in md and "Δ model − copy-last [95% CI]" in md
    t1 = (tmp_path / "rep" / "tables" / "table1_time.md").read_text()
    assert "Δ oracle − copy [95% CI]" in t1 and "Win (oracle)" in t1
    row = next(r for r in t1.splitlines() if "PSNR" in r)
    assert "*" in row.split("|")[-3] and "100% (10/10)" in row
    assert "capped at 50 dB" in md and "not LPIPS" in md


def test_the_seeds_and_cases_interval_holds_the_spread_of_training():
    """Two arms of two training seeds each: when the seeds of an arm disagree, the interval that
    resamples seeds as well as cases is wider than the cases-only one and still covers the truth."""
    import numpy as np

    from drnwm.metrics.stats import relative_reduction_ci, seeds_and_cases_relative_ci

    rng = np.random.default_rng(0)
    base = rng.uniform(40, 60, 400)
    a = np.stack([base * 1.00, base * 1.10], 1) + rng.normal(0, 1, (400, 2))   # seeds 10% apart
    b = np.stack([base * 0.95, base * 1.05], 1) + rng.normal(0, 1, (400, 2))   # 5% lower on average
    lo, hi = seeds_and_cases_relative_ci(a, b, n_resamples=2000)
    _, clo, chi = relative_reduction_ci(a.mean(1), b.mean(1), n_resamples=2000)
    assert lo < -0.0476 < hi  # the true change, 1.00 / 1.05 - 1
    assert hi - lo > 3 * (chi - clo)
    with pytest.raises(ValueError, match="same cases"):
        seeds_and_cases_relative_ci(a, b[:10])
