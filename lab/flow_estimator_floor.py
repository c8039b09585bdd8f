"""How good can the flow-EPE metric be? Score the TRUE future frame (what a perfect world model would
predict) with OpenCV's estimators against the exact flow from depth, relative to a zero flow
(= copy-last), and check the exact flow photometrically (warping the future frame onto the
reference with it must beat warping with zero flow or with the estimated flow). A sparse estimator
is scored too: Shi-Tomasi corners of the reference (valid pixels only, snapped to pixel centres)
tracked by pyramidal Lucas-Kanade on the frames enlarged 4x (matching.KLTMatcher's settings), a lost
track counted as zero flow, every corner kept (no forward-backward filter, which would pick the
points by the frame being scored); its mean and its per-pair median over the corners, each against
zero flow at the same corners.

    python lab/flow_estimator_floor.py --data data/arcs-64 --pairs 40 --frames-ahead 4
"""

from __future__ import annotations

import argparse
from pathlib import Path

import cv2
import numpy as np
import torch

from drnwm.data.gnm import GNMDataset
from drnwm.eval.flow import _grey_u8, exact_flow, farneback_flow
from drnwm.synthetic import World


def dis_flow(a, b, preset, scale):
    A, B = _grey_u8(a), _grey_u8(b)
    h, w = A.shape
    if scale > 1:
        A = cv2.resize(A, (w * scale, h * scale), interpolation=cv2.INTER_CUBIC)
        B = cv2.resize(B, (w * scale, h * scale), interpolation=cv2.INTER_CUBIC)
    f = cv2.DISOpticalFlow_create(preset).calc(A, B, None)
    if scale > 1:
        f = cv2.resize(f, (w, h), interpolation=cv2.INTER_AREA) / scale
    return f.astype(np.float64)


def lk_track_errors(fa, fb, exact, valid, s: int = 4):
    """(errors of the LK tracks, |exact flow|) at the reference's corners, original pixels."""
    A, B = _grey_u8(fa), _grey_u8(fb)
    h, w = A.shape
    A = cv2.resize(A, (w * s, h * s), interpolation=cv2.INTER_CUBIC)
    B = cv2.resize(B, (w * s, h * s), interpolation=cv2.INTER_CUBIC)
    mask = cv2.resize(valid.astype(np.uint8), (w * s, h * s), interpolation=cv2.INTER_NEAREST)
    c = cv2.goodFeaturesToTrack(A, 400, 0.005, 2.0 * s, mask=mask)
    if c is None:
        return np.zeros(0), np.zeros(0)
    uv = np.unique(np.round((c[:, 0] + 0.5) / s - 0.5).astype(int).clip(0, [w - 1, h - 1]), axis=0)
    uv = uv[valid[uv[:, 1], uv[:, 0]]]
    p0 = ((uv + 0.5) * s - 0.5).astype(np.float32).reshape(-1, 1, 2)
    p1, st, _ = cv2.calcOpticalFlowPyrLK(A, B, p0, None, winSize=(21, 21), maxLevel=4,
                                         criteria=(cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 30, 0.01))
    f = (p1[:, 0] - p0[:, 0]).astype(np.float64) / s
    f[st[:, 0] != 1] = 0.0
    e = exact[uv[:, 1], uv[:, 0]]
    return np.linalg.norm(f - e, axis=-1), np.linalg.norm(e, axis=-1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--pairs", type=int, default=40)
    ap.add_argument("--frames-ahead", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    torch.set_num_threads(1)
    ds, world = GNMDataset(a.data), World.load(a.data)
    cam, trajs, rng = ds.camera, ds.trajectories("test"), np.random.default_rng(a.seed)
    epe, photo, tracks = {}, {}, {}
    for k in range(a.pairs):
        t = trajs[k % len(trajs)]
        c = int(rng.integers(0, ds.num_frames(t) - a.frames_ahead))
        ref, gen = ds.poses(t)[c], ds.poses(t)[c + a.frames_ahead]
        _, dref = world.render(ref.double().numpy(), cam)
        _, dgen = world.render(gen.double().numpy(), cam)
        ex, val = exact_flow(dref, ref, gen, cam, dgen)
        fa, fb = ds.frame(t, c), ds.frame(t, c + a.frames_ahead)
        ests = {"zero flow (= copy-last)": np.zeros_like(ex), "farneback (drnwm eval)": farneback_flow(fa, fb)}
        for name, preset in (("DIS medium", cv2.DISOPTICAL_FLOW_PRESET_MEDIUM), ("DIS fast", cv2.DISOPTICAL_FLOW_PRESET_FAST)):
            for s in (2, 4):
                ests[f"{name} x{s} upscale"] = dis_flow(fa, fb, preset, s)
        for n, f in ests.items():
            epe.setdefault(n, []).append(np.linalg.norm(f[val] - ex[val], axis=-1).mean())
        err, mag = lk_track_errors(fa, fb, ex, val)
        if len(err) >= 8:
            for n, v in (("mean", err.mean() / mag.mean()), ("median", np.median(err) / np.median(mag)),
                         ("off > 3 px", np.mean(err > 3))):
                tracks.setdefault(n, []).append(v)
        ia = ((fa + 1) * 127.5).permute(1, 2, 0).numpy().astype(np.float32)
        ib = ((fb + 1) * 127.5).permute(1, 2, 0).numpy().astype(np.float32)
        yy, xx = np.mgrid[0:ia.shape[0], 0:ia.shape[1]].astype(np.float32)
        for n, f in (("exact", ex), ("zero", 0 * ex), ("farneback", ests["farneback (drnwm eval)"])):
            warped = cv2.remap(ib, xx + f[..., 0].astype(np.float32), yy + f[..., 1].astype(np.float32), cv2.INTER_LINEAR)
            photo.setdefault(n, []).append(np.abs(warped - ia)[val].mean())
    zero = np.mean(epe["zero flow (= copy-last)"])
    print(f"EPE of the TRUE frame {a.frames_ahead} ahead vs the exact flow, {a.pairs} test pairs (ratio to zero flow):")
    for n, v in epe.items():
        print(f"  {n:28s} {np.mean(v):6.2f} px  {np.mean(v) / zero:.2f}x")
    print(f"LK tracks at 4x, {len(tracks.get('mean', []))} pairs with >= 8 corners: mean error "
          f"{np.mean(tracks['mean']):.2f}x, median {np.mean(tracks['median']):.2f}x of zero flow's at the same corners "
          f"(mean of per-pair ratios); tracks off by more than 3 px: {np.mean(tracks['off > 3 px']):.0%}")
    print("photometric check, mean |future warped by flow - reference| (0-255) on valid pixels:")
    for n, v in photo.items():
        print(f"  {n:10s} {np.mean(v):6.2f}")


if __name__ == "__main__":
    main()
