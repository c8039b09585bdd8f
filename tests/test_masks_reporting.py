"""Runs record the share of gated mask triplets: the inference builder counts them on the world
model (one "masks requested, gated off in N%" note, updated in place), eval writes it to
results.json, its notes and the report, and warns above 90 %."""

from __future__ import annotations

import json
from types import SimpleNamespace

import pytest
import torch

from drnwm.masks import MaskConfig
from drnwm.masks.chunk import ChunkMasks, GateStats
from drnwm.rollout.inference_masks import chunk_masks_from_poses, mask_gating, reset_gate_stats


def _cm(gated):
    K = len(gated)
    m = torch.ones(K, 4, 4, dtype=torch.bool)
    m[[k for k, g in enumerate(gated) if not g], 0, 1] = False
    return ChunkMasks(m, m.clone(), torch.tensor([0.0 if g else 1.0 for g in gated]), torch.tensor(gated))


def test_gate_stats_note_and_warning():
    s = GateStats()
    assert "no triplet" in s.note() and s.gated_share is None
    s.add(_cm([True, True, False]))
    assert (s.triplets, s.gated, s.restricting) == (3, 2, 1)
    assert s.note().startswith("masks requested, gated off in 67% of 3 triplets") and "WARNING" not in s.note()
    s.add(_cm([True] * 20))
    d = s.to_dict()
    assert d["warn"] and d["gated_share"] == pytest.approx(22 / 23) and "WARNING: more than 90% gated" in d["note"]
    assert d["by_anchor_frame"] == {}  # no anchor frame given: no breakdown


def test_gate_stats_by_anchor_frame_and_merge():
    """The per-anchor breakdown counts each chunk under its anchor's frame, and `eval merge` sums it."""
    from drnwm.eval.merge import _merge_gating

    s = GateStats()
    s.add(_cm([False, False, True]), anchor_frame=4)
    s.add(_cm([True, True, True]), anchor_frame=8)
    s.add(_cm([True, False, True]), anchor_frame=4)
    d = s.to_dict()
    assert d["by_anchor_frame"] == {"4": {"triplets": 6, "gated": 3}, "8": {"triplets": 3, "gated": 3}}
    assert (d["triplets"], d["gated"]) == (9, 6)
    merged = _merge_gating([{"mask_gating": d}, {"mask_gating": d}])
    assert merged["by_anchor_frame"] == {"4": {"triplets": 12, "gated": 6}, "8": {"triplets": 6, "gated": 6}}
    old = {k: v for k, v in d.items() if k != "by_anchor_frame"}  # a results.json from before the breakdown
    assert _merge_gating([{"mask_gating": old}, {"mask_gating": d}])["triplets"] == 18


@pytest.fixture(scope="module")
def world64(tmp_path_factory):
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("gating") / "data"
    generate_dataset(root, trajectories=3, frames=72, size=64, seed=0, test_fraction=0.67, progress=False,
                     profile="arcs")
    return root


class _MaskedOracle:
    """The oracle's frames, plus the inference mask builder run on every chunk request (as
    ModelWorldModel does), so that eval sees a world model that uses masks."""

    def __init__(self, root, matcher):
        from drnwm.data.gnm import GNMDataset
        from drnwm.rollout.oracle import OracleWorldModel

        self.oracle = OracleWorldModel.from_dir(root)
        ds = GNMDataset(root)
        self.image_size, self.camera, self.device = (ds.image_size, ds.image_size), ds.camera, torch.device("cpu")
        self.model = SimpleNamespace(cfg=SimpleNamespace(input_size=16, patch_size=1))
        self.mask_config = MaskConfig(matcher=matcher, match_upscale=4.0 if matcher == "klt" else 1.0)
        self.matcher, self.use_masks, self.notes = None, True, list(self.oracle.notes)

    def __getattr__(self, name):
        return getattr(self.oracle, name)

    def generate(self, requests, generator=None):
        chunks = [r for r in requests if r.future is not None]
        if chunks:
            chunk_masks_from_poses(self, chunks)
        return self.oracle.generate(requests, generator)


def test_eval_records_the_gated_share(world64, tmp_path):
    from drnwm.eval.report import build_report
    from drnwm.eval.config import EvalConfig
    from drnwm.eval.metric_set import MetricSet
    from drnwm.eval.runner import run_eval

    metrics = MetricSet(lpips_random=True, fid=False)
    common = dict(data=str(world64), seeds=[0], horizons=[2], protocols=["rollout"], progress=False, mode="anchor",
                  cases=2, baselines=False)
    out = {}
    for matcher in ("sift", "klt", "exact"):
        wm = _MaskedOracle(world64, "klt" if matcher == "exact" else matcher)
        if matcher == "exact":  # the labelled upper bound: correspondences from the world's depth
            from drnwm.synthetic.geometry import ExactCorrespondences

            wm.exact_correspondences = ExactCorrespondences(world64)
        res = run_eval(EvalConfig(checkpoint="oracle", out=str(tmp_path / matcher), name=matcher, **common), metrics,
                       world_model=wm)
        saved = json.loads((tmp_path / matcher / "results.json").read_text())
        g = saved["mask_gating"]
        assert g["triplets"] > 0 and g == res["mask_gating"]
        # every chunk counted under its anchor's frame (interval 4, 2 s = frame 8: anchors 4 and 8)
        per_anchor = g["by_anchor_frame"]
        assert set(per_anchor) == {"4", "8"}
        assert sum(c["triplets"] for c in per_anchor.values()) == g["triplets"]
        assert sum(c["gated"] for c in per_anchor.values()) == g["gated"]
        notes = [n for n in saved["notes"] if n.startswith("masks requested")]
        assert notes == [g["note"]] and f"gated off in {100 * g['gated_share']:.0f}%" in notes[0]
        out[matcher] = g
        # a second run on the same world model counts afresh
        reset_gate_stats(wm)
        assert wm.mask_stats.triplets == 0 and not any(n.startswith("masks requested") for n in wm.notes)
    print({k: (v["gated"], v["triplets"]) for k, v in out.items()})
    assert out["sift"]["warn"] and "WARNING" in out["sift"]["note"]  # 64 px, SIFT at 1x: all gated
    assert out["klt"]["gated_share"] < out["sift"]["gated_share"]
    assert out["exact"]["gated_share"] < out["klt"]["gated_share"]
    md = build_report([res], tmp_path / "rep")["markdown"].read_text()
    assert "masks requested, gated off in" in md


def test_no_masks_no_gating_record():
    assert mask_gating(SimpleNamespace(use_masks=False)) is None
    assert mask_gating(SimpleNamespace(use_masks=True))["triplets"] == 0


def test_exact_correspondences_follow_the_commanded_geometry(world64):
    """ExactCorrespondences: every pair lies on its epipolar line (F from the two poses), a pose paired
    with itself maps every pixel onto itself, and eval refuses the option for a model without masks."""
    from drnwm.errors import ConfigError
    from drnwm.eval.config import EvalConfig
    from drnwm.eval.runner import run_eval
    from drnwm.geometry.epipolar import epipolar_distance, fundamental_from_se2
    from drnwm.synthetic.geometry import ExactCorrespondences

    exact = ExactCorrespondences(world64, stride=2)
    p, f = torch.tensor([0.0, 0.0, 0.0], dtype=torch.float64), torch.tensor([0.4, 0.05, 0.12], dtype=torch.float64)
    xp, xf = exact(p, f)
    assert xp.shape == xf.shape and 50 < len(xp) <= 32 * 32
    assert (xp % 2 == 0).all()  # every 2nd pixel centre of p
    d = epipolar_distance(fundamental_from_se2(p, f, exact.camera), xp.double(), xf.double())
    assert float(d.abs().max()) < 1e-3
    xs, ys = exact(p, p)
    assert torch.allclose(xs, ys, atol=1e-4)
    with pytest.raises(ConfigError, match="AC-DiT with masks"):
        run_eval(EvalConfig(checkpoint="oracle", data=str(world64), out="unused", seeds=[0], horizons=[1], cases=1,
                            progress=False, mask_correspondences="exact"))
