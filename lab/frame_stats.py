"""What separates two sets of predicted frames besides PSNR? Sharpness, contrast, colour and KID.

    python lab/frame_stats.py runs/A/frames_rollout.npz runs/B/frames_rollout.npz [--names A,B] [--blur 0.5,1,1.5,2]

Reads the frames `drnwm eval --save-frames` writes (the same cases and horizons in both files) and
prints per horizon, for the true frames, the last observation (copy-last without the tokenizer) and
each run (first seed): the mean Laplacian variance of
the grey image (high-frequency energy; a blurred frame has less), the mean per-image grey standard
deviation (contrast), the mean absolute difference of the per-image mean colour to the true frame's
(colour shift), and KID (pool3 of the shipped Inception) against the true frames. With --blur it also
scores the true frames blurred by a Gaussian of each sigma (px) the same way: how much KID a given
loss of sharpness alone costs at this resolution. With --tokenizer DIR (an autoencoder folder, e.g. a
checkpoint's tokenizer/) it scores the true frames passed through that tokenizer (decode(encode(x)):
the evaluation's oracle row), the best a model predicting in that latent space can do. --strip PNG
draws case --strip-case at every horizon: the true frame, its reconstruction (with --tokenizer) and
each run's prediction (first seed).
"""

from __future__ import annotations

import argparse
from types import SimpleNamespace

import cv2
import numpy as np

from drnwm.eval.scoring import tokenizer_roundtrip
from drnwm.metrics.perceptual import InceptionFeatures, kernel_inception_distance
from drnwm.utils.images import as_images, to_uint8


def grey(frames: np.ndarray) -> np.ndarray:
    return np.stack([cv2.cvtColor(f, cv2.COLOR_RGB2GRAY) for f in frames]).astype(np.float64)


def pool3(frames: np.ndarray, inception) -> np.ndarray:
    """uint8 (N, H, W, 3) -> Inception pool3 features (N, 2048)."""
    return inception.extract(as_images(frames), taps=())["pool"]


def stats(frames: np.ndarray, gt: np.ndarray, gt_feats: np.ndarray, inception) -> dict:
    g = grey(frames)
    lap = np.mean([cv2.Laplacian(x, cv2.CV_64F).var() for x in g])
    colour = np.abs(frames.reshape(len(frames), -1, 3).mean(1) - gt.reshape(len(gt), -1, 3).mean(1)).mean()
    feats = pool3(frames, inception)
    return {"laplacian_var": lap, "grey_std": g.reshape(len(g), -1).std(1).mean(), "colour_shift": colour,
            "kid": kernel_inception_distance(feats, gt_feats)["kid"]}


def reconstructed(frames: np.ndarray, tokenizer) -> np.ndarray:
    """uint8 (N, H, W, 3) -> decode(encode(x)) as uint8 (N, H, W, 3), with the evaluation's own
    oracle-row round trip (`drnwm.eval.scoring.tokenizer_roundtrip`)."""
    images, _ = tokenizer_roundtrip(SimpleNamespace(tokenizer=tokenizer), as_images(frames))
    return to_uint8(images)


def write_strip(path: str, gt: np.ndarray, horizons, runs, names, tokenizer, case: int) -> None:
    """One case as a grid: rows = true, reconstruction (if a tokenizer), each run; columns = horizons."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [("true", gt[case])]
    if tokenizer is not None:
        rows.append(("through the tokenizer", reconstructed(gt[case], tokenizer)))
    rows += [(n, r["pred"][0, case]) for n, r in zip(names, runs)]
    fig, axes = plt.subplots(len(rows), len(horizons), figsize=(2.0 * len(horizons), 2.0 * len(rows)), squeeze=False)
    for i, (label, frames) in enumerate(rows):
        for j, h in enumerate(horizons):
            ax = axes[i, j]
            ax.imshow(frames[j], interpolation="nearest")
            ax.set_xticks([]), ax.set_yticks([])
            if i == 0:
                ax.set_title(f"{h:g} s")
            if j == 0:
                ax.set_ylabel(label, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    print(f"wrote {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("frames", nargs="+", help="frames_<protocol>.npz files of `drnwm eval --save-frames`")
    ap.add_argument("--names", default=None)
    ap.add_argument("--blur", default="", help="Gaussian sigmas (px) to blur the true frames with, e.g. 0.5,1,2")
    ap.add_argument("--tokenizer", default=None, help="an autoencoder tokenizer folder: also score its reconstruction "
                    "of the true frames (the oracle row)")
    ap.add_argument("--strip", default=None, help="write a PNG of one case: truth, reconstruction, each run")
    ap.add_argument("--strip-case", type=int, default=0)
    ap.add_argument("--strip-only", action="store_true", help="write the strip and skip the statistics")
    args = ap.parse_args()
    runs = [np.load(p, allow_pickle=False) for p in args.frames]
    names = args.names.split(",") if args.names else args.frames
    gt, horizons = runs[0]["gt"], runs[0]["horizons"]
    for r, p in zip(runs[1:], args.frames[1:]):
        if r["gt"].shape != gt.shape or not (r["gt"] == gt).all():
            raise SystemExit(f"{p}: other cases or horizons than {args.frames[0]}")
    tokenizer = None
    if args.tokenizer:
        from drnwm.tokenizers import build_tokenizer

        tokenizer = build_tokenizer({"name": "autoencoder", "path": args.tokenizer})
    if args.strip:
        if not 0 <= args.strip_case < len(gt):
            raise SystemExit(f"--strip-case {args.strip_case}: the files hold cases 0..{len(gt) - 1}")
        write_strip(args.strip, gt, horizons, runs, names, tokenizer, args.strip_case)
        if args.strip_only:
            return
    inception = InceptionFeatures()
    sigmas = [float(x) for x in args.blur.split(",") if x]
    print(f"{len(gt)} cases; KID against the true frames of the same horizon (pool3, unbiased)")
    for hi, h in enumerate(horizons):
        true = gt[:, hi]
        tf = pool3(true, inception)
        rows = [("true frames", true), ("last observation (copy-last, raw)", runs[0]["obs"])]
        rows += [(n, r["pred"][0, :, hi]) for n, r in zip(names, runs)]
        rows += [(f"true, blurred sigma {s:g} px", np.stack([cv2.GaussianBlur(f, (0, 0), s) for f in true]))
                 for s in sigmas]
        if tokenizer is not None:
            rows.append(("true, through the tokenizer (oracle)", reconstructed(true, tokenizer)))
        print(f"-- {h:g} s")
        for name, frames in rows:
            st = stats(frames, true, tf, inception)
            print(f"  {name:40s} Laplacian var {st['laplacian_var']:8.1f}  grey std {st['grey_std']:5.1f}  "
                  f"colour shift {st['colour_shift']:5.1f}  KID {st['kid']:.4f}")


if __name__ == "__main__":
    main()
