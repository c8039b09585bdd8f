"""`drnwm eval` over rollouts on a tiny synthetic world: the oracle against a drifting oracle."""

from __future__ import annotations

import json
import math

import pytest
import torch

from drnwm.eval.config import EvalConfig
from drnwm.eval.metric_set import MetricSet
from drnwm.eval.runner import run_eval


@pytest.fixture(scope="module")
def world_dir(tmp_path_factory):
    from drnwm.synthetic import generate_dataset

    root = tmp_path_factory.mktemp("evalworld") / "data"
    generate_dataset(root, trajectories=3, frames=72, size=48, seed=0, test_fraction=0.67, progress=False)
    return root


@pytest.fixture(scope="module")
def metrics():
    return MetricSet(lpips_random=True)


def _drifting_oracle(root, yaw_per_frame=0.05):
    """Renders frame t (1..horizon) at the commanded pose turned by t * yaw_per_frame: drift that grows."""
    from drnwm.rollout.oracle import OracleWorldModel

    base = OracleWorldModel.from_dir(root)

    def render(poses):
        return base.render_fn(poses)

    class Drift(OracleWorldModel):
        def generate(self, requests, generator=None):
            out = []
            for r in requests:
                p = r.target_poses.clone()
                p[:, 2] += torch.tensor([float(k) for k in r.meta["targets"]]) * yaw_per_frame
                out.append(render(p))
            return out

    return Drift(render, base.image_size, base.camera)


def test_oracle_beats_drifting_oracle(world_dir, metrics, tmp_path):
    common = dict(data=str(world_dir), seeds=[0, 1], horizons=[1, 2], protocols=["rollout", "time"], progress=False)
    good = run_eval(EvalConfig(checkpoint="oracle", out=str(tmp_path / "good"), name="oracle", **common), metrics)
    bad = run_eval(EvalConfig(checkpoint="oracle", out=str(tmp_path / "bad"), name="drift", **common), metrics,
                   world_model=_drifting_oracle(world_dir))
    assert (world_dir / "splits" / "test" / "rollout.pkl").is_file()  # generated index
    saved = json.loads((tmp_path / "good" / "results.json").read_text())
    assert saved["schema"] == "drnwm-eval/1" and set(saved["protocols"]) == {"rollout", "time"}
    for proto in ("rollout", "time"):
        g, b = good["protocols"][proto], bad["protocols"][proto]
        assert g["n_cases"] == 2
        for h in ("1", "2"):
            assert g["perceptual"][h]["psnr"]["mean"] > b["perceptual"][h]["psnr"]["mean"] + 3
            assert g["perceptual"][h]["lpips"]["mean"] < b["perceptual"][h]["lpips"]["mean"]
            assert g["perceptual"][h]["fid"]["mean"] < b["perceptual"][h]["fid"]["mean"]
            assert "unavailable" in g["perceptual"][h]["dreamsim"]
        ge, be = g["geometric"]["1"]["gt_reproj"]["mean"], b["geometric"]["1"]["gt_reproj"]["mean"]
        print(f"{proto}: GT-RE 1s oracle {ge:.3f} px, drifting oracle {be:.3f} px; PSNR 1s "
              f"{g['perceptual']['1']['psnr']['mean']:.2f} vs {b['perceptual']['1']['psnr']['mean']:.2f} dB")
        # measured: oracle 1.168 px, drifting oracle 9.459 px (8.1x); a NaN (no matches) fails
        assert math.isfinite(ge) and math.isfinite(be) and ge < 1.5 and be > 3 * ge
    assert good["unavailable"]["lpips_note"].startswith("LPIPS computed with a RANDOM")
    assert (tmp_path / "good" / "strips.npz").is_file()


def test_eval_cli_writes_results_and_report(world_dir, tmp_path):
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    out = tmp_path / "cli"
    res = CliRunner().invoke(build_app(), ["eval", "--checkpoint", "oracle", "--data", str(world_dir), "--out", str(out),
                                           "--seeds", "0", "--horizons", "1", "--no-fid", "--cases", "1"])
    assert res.exit_code == 0, res.output
    data = json.loads((out / "results.json").read_text())
    assert data["protocols"]["rollout"]["n_cases"] == 1
    assert "disabled" in data["protocols"]["rollout"]["perceptual"]["1"]["fid"]["unavailable"]
    assert (out / "report" / "report.html").is_file()
    assert data["config"]["use_future"] is None and data["config"]["use_chunk_attn"] is None
    res = CliRunner().invoke(build_app(), ["eval", "--checkpoint", "oracle", "--data", str(world_dir), "--out",
                                           str(out), "--mode", "sideways"])
    assert res.exit_code != 0
    # Table 6's switches reach the run (a world model that is not an AC-DiT notes that it ignores them)
    res = CliRunner().invoke(build_app(), ["eval", "--checkpoint", "oracle", "--data", str(world_dir), "--out",
                                           str(tmp_path / "switched"), "--seeds", "0", "--horizons", "1", "--no-fid",
                                           "--cases", "1", "--no-future", "--no-chunk-attn", "--mask"])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "switched" / "results.json").read_text())
    assert (data["config"]["use_future"], data["config"]["use_mask"], data["config"]["use_chunk_attn"]) == \
        (False, True, False)
    assert any("component switches ignored" in n for n in data["notes"])


def test_ablate_builds_tables_5_and_6(world_dir, tmp_path):
    from drnwm.eval.ablate import VARIANTS, run_ablation

    res = run_ablation("oracle", str(world_dir), tmp_path / "abl", cases=2, seeds=(0,), steps=1, horizons=(1,),
                       intervals=(4, 2), default_interval=4, metrics=MetricSet(fid=False), progress=False)
    t5, t6 = res["tables"]
    assert [r[0] for r in t5.rows] == ["AR (4 fps)", "AR (1 fps)", "Ours (anchor)"]  # NWM's two AR protocols
    assert len(t6.rows) == len(VARIANTS) and t6.header[3:5] == ["SE Int.=3 ↓", "SE Int.=1 ↓"]
    # the oracle ignores conditioning: every variant gives the same (finite) Sampson error
    assert len({r[3] for r in t6.rows}) == 1 and t6.rows[0][3] not in ("-", "n/a")
    assert "Table 6" in res["markdown"].read_text()


def test_planning_protocol_with_the_oracle(world_dir, tmp_path):
    res = run_eval(EvalConfig(checkpoint="oracle", data=str(world_dir), out=str(tmp_path / "plan"), seeds=[0],
                              cases=1, protocols=["planning"], mode="ar", progress=False), MetricSet(fid=False))
    p = res["protocols"]["planning"]
    assert p["cost"] == "pixel_mse (LPIPS unavailable)" and "unavailable" in p["lpips"]
    print("planning (oracle, 1 case): " + ", ".join(f"{k.upper()} {p[k]['mean']:.3f} m" for k in ("ate", "fde", "rpe")))
    # measured ATE 0.356 / FDE 0.193 / RPE 0.105 m (the robot covers at most 4.8 m); bounds ~2x that
    for k, bound in (("ate", 0.7), ("fde", 0.4), ("rpe", 0.2)):
        assert p[k]["n"] == 1 and 0 <= p[k]["mean"] < bound, (k, p[k])


def test_copy_last_baseline_is_worse_than_the_oracle(world_dir, tmp_path):
    common = dict(data=str(world_dir), seeds=[0], cases=1, horizons=[2], geometric=False, progress=False)
    m = MetricSet(fid=False)
    copy = run_eval(EvalConfig(checkpoint="copy-last", out=str(tmp_path / "c"), **common), m)
    good = run_eval(EvalConfig(checkpoint="oracle", out=str(tmp_path / "o"), **common), m)
    p = lambda r: r["protocols"]["rollout"]["perceptual"]["2"]["psnr"]["mean"]  # noqa: E731
    assert p(copy) < p(good) - 3


def test_generated_index_has_the_standard_size_not_the_first_runs(tmp_path):
    """The synthetic world's index is generated at the protocol's standard size; a run asking for
    fewer cases takes a prefix instead of shrinking the index that later runs will read."""
    from drnwm.data.index import candidate_cases, get_protocol, trajectory_lengths
    from drnwm.data.layout import load_index
    from drnwm.eval.protocols import ensure_index
    from drnwm.synthetic import generate_dataset

    root = tmp_path / "data"
    generate_dataset(root, trajectories=4, frames=90, size=16, seed=1, test_fraction=0.5, progress=False)
    path = ensure_index(root, "rollout", 1)
    rows = load_index(path)
    expected = min(get_protocol("rollout").default_n, len(candidate_cases(trajectory_lengths(root), "rollout")))
    assert len(rows) == expected > 1


def test_fast_path_and_component_switches_reach_the_model(world_dir, tmp_path):
    """fast=True: the world model samples through FastModel, and the Table 6 switches still reach
    it (FastModel keeps its own ac_cfg)."""
    from drnwm.rollout.factory import load_world_model
    from drnwm.fastpath import FastModel
    from drnwm.models import ACDiT, ACDiTConfig, cdit_config, save_pretrained

    cfg = cdit_config("CDiT-micro", input_size=48, in_channels=3, patch_size=4)
    save_pretrained(ACDiT(ACDiTConfig(cdit=cfg)), tmp_path / "ckpt",
                    extra_config={"tokenizer": {"name": "pixel"}, "image_size": 48})
    from drnwm.data.gnm import GNMDataset

    ds = GNMDataset(world_dir)
    wm = load_world_model(tmp_path / "ckpt", ds, fast=True, use_chunk_attn=False)
    assert isinstance(wm.model, FastModel) and wm.model.ac_cfg.use_chunk_attn is False
    assert any("fast inference path" in n for n in wm.notes)
    # the notes tell a component switched off at inference from one the model was trained without
    assert any("chunk attention switched off at inference" in n for n in wm.notes)
    assert not any("not in this model" in n for n in wm.notes)  # trained with all three
    save_pretrained(ACDiT(ACDiTConfig(cdit=cfg, use_mask=False)), tmp_path / "nomask",
                    extra_config={"tokenizer": {"name": "pixel"}, "image_size": 48})
    wm = load_world_model(tmp_path / "nomask", ds)
    assert "epipolar masks: not in this model (trained without)" in wm.notes
    assert not any("switched off" in n for n in wm.notes)


def test_step_runs_nwms_1fps_ar_protocol(world_dir, metrics, tmp_path):
    """--step 4: one AR call per second (NWM's 1 fps rollout), each target 4 frames past the last."""
    from drnwm.rollout.oracle import OracleWorldModel

    class Counting(OracleWorldModel):
        targets: list = []

        def generate(self, requests, generator=None):
            Counting.targets += [list(r.meta["targets"]) for r in requests]
            return super().generate(requests, generator)

    base = OracleWorldModel.from_dir(world_dir)
    common = dict(checkpoint="oracle", data=str(world_dir), seeds=[0], cases=1, horizons=[1, 2], fid=False,
                  geometric=False, baselines=False, progress=False)
    for step, want in ((1, [[t] for t in range(1, 9)]), (4, [[4], [8]])):
        Counting.targets = []
        res = run_eval(EvalConfig(out=str(tmp_path / f"s{step}"), step=step, **common), metrics,
                       world_model=Counting(base.render_fn, base.image_size, base.camera))
        assert Counting.targets == want
        assert res["config"]["step"] == step and res["name"] == f"oracle (ar {4 // step} fps)"
        assert math.isfinite(res["protocols"]["rollout"]["perceptual"]["2"]["psnr"]["mean"])


@pytest.mark.parametrize("bad", [dict(step=3), dict(step=4, mode="anchor"), dict(step=0)])
def test_step_that_misses_a_horizon_or_mode_is_refused(world_dir, metrics, tmp_path, bad):
    from drnwm.errors import ConfigError

    with pytest.raises(ConfigError, match="--step"):
        run_eval(EvalConfig(checkpoint="oracle", data=str(world_dir), out=str(tmp_path / "x"), seeds=[0], cases=1,
                            horizons=[1, 2], progress=False, **bad), metrics)
