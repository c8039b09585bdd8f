"""`drnwm masks build` and `drnwm masks show`."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer

from drnwm.data.gnm import GNMDataset
from drnwm.masks.cache import MaskCache, build_cache
from drnwm.masks.epipolar import MaskConfig, build_triplet_masks
from drnwm.masks.viz import draw_triplet
from drnwm.matching import build_matcher


def register(app: typer.Typer) -> None:
    masks = typer.Typer(no_args_is_help=True, help="Bidirectional epipolar masks: build the cache, draw a triplet.")
    app.add_typer(masks, name="masks")

    @masks.command("build")
    def build(
        data: Path = typer.Option(..., "--data", help="GNM-format dataset folder"),
        source: str = typer.Option("matches", "--source", help="matches (the paper) | poses"),
        workers: int = typer.Option(2, "--workers", help="worker processes"),
        chunk: int = typer.Option(3, "--chunk", help="chunk length K"),
        out: Optional[Path] = typer.Option(None, "--out", help="cache root (default DATA/mask_cache)"),
        matcher: str = typer.Option("sift", "--matcher", help="sift | klt | dense (both at 4x by default) | loftr"),
        loftr_weights: Optional[Path] = typer.Option(None, "--loftr-weights", help="local LoFTR state dict"),
        variant: str = typer.Option("point", "--variant", help="point | line"),
        split: str = typer.Option("train", "--split", help="dataset split whose triplets are cached"),
        sift_upscale: float = typer.Option(1.0, "--sift-upscale",
                                           help="SIFT on images enlarged this much (small images: e.g. 4 for 64 px)"),
    ) -> None:
        """Precompute the masks of every training triplet (resumable, atomic shards)."""
        spec = {"name": matcher}
        if matcher == "sift" and sift_upscale != 1:
            spec["upscale"] = sift_upscale
        if matcher == "loftr":
            spec["weights_path"] = str(loftr_weights)
        folder = build_cache(data, out, source=source, matcher_spec=spec, cfg=MaskConfig(variant=variant),
                             chunk=chunk, workers=workers, split=split)
        typer.echo(f"{len(MaskCache(folder))} masks in {folder}")

    @masks.command("show")
    def show(
        data: Path = typer.Option(..., "--data", help="dataset folder (GNM layout)"),
        traj: str = typer.Option(..., "--traj", help="trajectory name (a folder of the dataset)"),
        past: int = typer.Option(..., "--past", help="frame index of the past frame"),
        goal: int = typer.Option(..., "--goal", help="frame index of the goal (the generated frame)"),
        future: int = typer.Option(..., "--future", help="frame index of the future anchor"),
        out: Path = typer.Option(..., "--out", help="PNG path"),
        source: str = typer.Option("matches", "--source", help="matches (the paper) | poses"),
        variant: str = typer.Option("point", "--variant", help="point | line"),
        sift_upscale: float = typer.Option(1.0, "--sift-upscale", help="SIFT on images enlarged this much"),
    ) -> None:
        """Draw a triplet: matches, both epipolar lines, their intersection, and the mask."""
        cfg = MaskConfig(variant=variant)
        ds = GNMDataset(data, image_size=cfg.image_size[0])
        imgs = [ds.frame(traj, i) for i in (past, goal, future)]
        poses = ds.poses(traj)
        matcher = build_matcher({"name": "sift", "upscale": sift_upscale})
        t = build_triplet_masks(imgs[0], imgs[1], imgs[2], source=source, matcher=matcher, camera=ds.camera,
                                pose_p=poses[past], pose_g=poses[goal], pose_f=poses[future], cfg=cfg)
        draw_triplet(*imgs, t, out, title=f"{traj}: p={past} g={goal} f={future} ({source})")
        typer.echo(f"wrote {out} (r={t.reliability:.2f}, valid={t.result.n_valid}, gated={t.gated})")
