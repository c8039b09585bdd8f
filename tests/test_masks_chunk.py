"""The chunk-mask builder shared by training and inference (drnwm.masks.chunk), the KLT matcher it
uses at 64 px, and the high-resolution geometry frames of the synthetic world."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from drnwm.masks import MaskConfig
from drnwm.masks.chunk import chunk_masks, matcher_for, smooth_chunk

SIZE, GRID = 64, 16


@pytest.fixture(scope="module")
def arcs(tmp_path_factory):
    from drnwm.data.gnm import GNMDataset
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("arcs") / "data"
    generate_dataset(root, trajectories=1, frames=24, size=SIZE, seed=0, test_fraction=0.0, progress=False,
                     profile="arcs")
    return root, GNMDataset(root)


def _cfg(**kw):
    return MaskConfig(image_size=(SIZE, SIZE), grid=(GRID, GRID), **kw)


def test_training_and_inference_build_identical_masks(arcs):
    """MaskedChunks (training, masks.source poses) and chunk_masks_from_poses (inference) give the
    same masks for the same trajectory window, and these masks restrict attention (not all True)."""
    from drnwm.data.samples import ChunkSamples
    from drnwm.rollout.api import GenerationRequest
    from drnwm.rollout.inference_masks import chunk_masks_from_poses
    from drnwm.masks.samples import MaskedChunks

    root, ds = arcs
    cfg = _cfg(matcher="klt", match_upscale=4.0)
    chunks = ChunkSamples(ds, chunk_size=3, split=None, context_size=4, seed=0)
    train = MaskedChunks(chunks, cfg, "poses", smooth=(cfg.alpha, cfg.tau_temp))
    model = SimpleNamespace(cfg=SimpleNamespace(input_size=GRID, patch_size=1))
    restricting, picked = 0, range(0, len(train), 3)
    for i in picked:
        item = train[i]
        wm = SimpleNamespace(model=model, image_size=(SIZE, SIZE), matcher=None, camera=ds.camera, mask_config=cfg,
                             device=torch.device("cpu"))
        req = GenerationRequest(context=item["context"], rel_poses=torch.zeros(3, 3), rel_t=torch.ones(3).long(),
                                future=item["future"], context_poses=item["poses_context"],
                                target_poses=item["poses_targets"], future_pose=ds.poses(item["traj"])[item["future_idx"]])
        mp, mf = chunk_masks_from_poses(wm, [req])
        assert torch.equal(mp[0], item["mask_past"]) and torch.equal(mf[0], item["mask_future"])
        restricting += int((~item["mask_past"]).any())
    assert restricting >= len(picked) // 2, f"only {restricting} of {len(picked)} chunks restrict attention"


def test_chunk_masks_gate_and_smooth_like_the_triplet_builder(arcs):
    """chunk_masks = build_triplet_masks per goal (shared p-f matches) + smooth_chunk_masks."""
    from drnwm.masks import build_triplet_masks, smooth_chunk_masks

    _, ds = arcs
    cfg = _cfg(matcher="klt", match_upscale=4.0)
    m = matcher_for(cfg)
    P = ds.poses("traj_0000")
    c, goals, f = 8, [9, 10, 11], 12
    cm = chunk_masks(ds.frame("traj_0000", c), ds.frame("traj_0000", f), ds.camera, P[c], P[goals], P[f], cfg, m)
    tms = [build_triplet_masks(ds.frame("traj_0000", c), None, ds.frame("traj_0000", f), source="poses", matcher=m,
                               camera=ds.camera, pose_p=P[c], pose_g=P[g], pose_f=P[f], cfg=cfg) for g in goals]
    assert torch.equal(cm.mask_past, smooth_chunk_masks(torch.stack([t.M_past for t in tms]), 0.6, 0.5))
    assert torch.equal(cm.mask_future, smooth_chunk_masks(torch.stack([t.M_fut for t in tms]), 0.6, 0.5))
    assert cm.gated.tolist() == [t.gated for t in tms]
    assert torch.allclose(cm.reliability, torch.tensor([t.reliability for t in tms]))
    # gated goals have all-True raw masks; smooth_chunk derives `gated` from tau_rel by default
    s = smooth_chunk([torch.ones(4, 4, dtype=torch.bool)] * 2, [torch.ones(4, 4, dtype=torch.bool)] * 2, [0.05, 0.5],
                     MaskConfig(grid=(2, 2)))
    assert s.gated.tolist() == [True, False] and s.num_gated == 1 and len(s) == 2


def test_sift_at_64px_gates_everything_klt_at_4x_does_not(arcs):
    """The measured small-image problem and its fix, on one 64 px arcs trajectory."""
    _, ds = arcs
    P = ds.poses("traj_0000")
    shares = {}
    for name, up in (("sift", 1.0), ("klt", 4.0)):
        cfg = _cfg(matcher=name, match_upscale=up)
        m = matcher_for(cfg)
        gated = [chunk_masks(ds.frame("traj_0000", c), ds.frame("traj_0000", c + 4), ds.camera, P[c], P[c + 1:c + 4],
                             P[c + 4], cfg, m).gated.float().mean().item() for c in range(3, 20, 2)]
        shares[name] = float(np.mean(gated))
    assert shares["sift"] > 0.9 and shares["klt"] < 0.5, shares


def test_klt_matches_are_geometrically_right(arcs):
    """KLT tracks at 4x that the masks use (within 3 px of the pose line) lie near the exact
    correspondence (the world's depth; test only), as often as SIFT's at 4x, and there are several
    times as many (the measured values: docs/masks.md, "Small images")."""
    from drnwm.geometry.camera import backproject, project_points
    from drnwm.geometry.epipolar import epipolar_distance, fundamental_from_se2
    from drnwm.matching import DenseFlowMatcher, KLTMatcher, SiftMatcher
    from drnwm.synthetic import World

    root, ds = arcs
    world, cam = World.load(root), ds.camera
    P = ds.poses("traj_0000")
    out = {}
    for name, m in (("klt", KLTMatcher(upscale=4)), ("sift", SiftMatcher(upscale=4)),
                    ("dense", DenseFlowMatcher(upscale=4))):
        errs, counts = [], []
        for c in range(3, 20, 2):
            f = c + 4
            ka, kb, conf = m.match(ds.frame("traj_0000", c), ds.frame("traj_0000", f))
            assert ((conf > 0) & (conf <= 1)).all()
            _, depth = world.render(P[c].numpy(), cam, supersample=1)
            u, v = ka[:, 0].round().long().clamp(0, SIZE - 1), ka[:, 1].round().long().clamp(0, SIZE - 1)
            d = torch.from_numpy(depth)[v, u].double()
            near = epipolar_distance(fundamental_from_se2(P[c], P[f], cam), ka.double(), kb.double()) <= 3
            sel = near & torch.isfinite(d)
            xf, _ = project_points(backproject(ka[sel].double(), d[sel], P[c], cam), P[f], cam)
            errs.append((xf - kb[sel].double()).norm(dim=-1))
            counts.append(int(near.sum()))
        e = torch.cat(errs)
        out[name] = (float(e.median()), float((e < 1.5).float().mean()), float(np.median(counts)))
    print("median error px, share within 1.5 px, median pose-consistent matches per chunk:", out)
    assert out["klt"][0] < 1.2 and out["klt"][1] > 0.5, out
    assert out["klt"][2] >= 2 * out["sift"][2], out
    # the dense (DIS flow) matcher: as accurate as KLT where it keeps a match, more of them on true frames
    assert out["dense"][0] < 1.2 and out["dense"][1] > 0.5 and out["dense"][2] >= out["klt"][2], out


def test_dense_matcher_spec_determinism_and_flat_images(arcs):
    """build_matcher rebuilds the dense matcher from its spec; matching is deterministic; an image with no
    texture gives no matches (any flow agrees with itself there); bad settings are errors."""
    from drnwm.matching import DenseFlowMatcher, build_matcher

    root, ds = arcs
    m = DenseFlowMatcher(upscale=4)
    a, b = ds.frame("traj_0000", 3), ds.frame("traj_0000", 6)
    first = m.match(a, b)
    again = m.match(a, b)
    assert len(first[0]) > 20 and all(torch.equal(x, y) for x, y in zip(first, again))
    assert build_matcher(m.spec()).spec() == m.spec()
    flat = np.full((SIZE, SIZE, 3), 120, np.uint8)
    assert len(m.match(flat, flat)[0]) == 0
    for bad in ({"upscale": 0.5}, {"stride": 0}, {"fb_threshold": 0}, {"preset": "slow"}):
        with pytest.raises(ValueError):
            DenseFlowMatcher(**bad)
    assert MaskConfig(matcher="dense", match_upscale=4.0).matcher == "dense"


def test_matcher_config_validation_and_cache_key():
    from drnwm.errors import ConfigError

    with pytest.raises(ConfigError):
        MaskConfig(matcher="orb")
    with pytest.raises(ConfigError):
        MaskConfig(match_upscale=0.5)
    # the new fields at their defaults leave existing mask-cache keys unchanged
    assert MaskConfig().key(source="poses") == MaskConfig(matcher="sift", match_upscale=1.0).key(source="poses")
    assert MaskConfig().key(source="poses") != MaskConfig(matcher="klt", match_upscale=4.0).key(source="poses")
    assert MaskConfig.from_dict(MaskConfig(matcher="klt", match_upscale=4.0).to_dict()).matcher == "klt"


def test_geometry_frames_render_the_dataset_view_at_scale(arcs):
    """GeometryFrames(scale 4) shows the same view as the dataset frame: box-downsampled to 64 px it
    is close to the stored frame, and its camera is the dataset camera resized."""
    from drnwm.matching import to_uint8_image
    from drnwm.synthetic.geometry import GeometryFrames

    root, ds = arcs
    geo = GeometryFrames(root, 4)
    P = ds.poses("traj_0000")
    hi = geo.frame(P[5])
    assert hi.shape == (4 * SIZE, 4 * SIZE, 3) and hi.dtype == np.uint8
    assert geo.camera == ds.camera.resized(4 * SIZE, 4 * SIZE)
    lo = hi.reshape(SIZE, 4, SIZE, 4, 3).mean((1, 3))
    ref = to_uint8_image(ds.frame("traj_0000", 5)).astype(float)
    other = to_uint8_image(ds.frame("traj_0000", 15)).astype(float)
    assert np.abs(lo - ref).mean() < 0.3 * np.abs(lo - other).mean()
    assert geo.frame(P[5]) is hi  # cached
