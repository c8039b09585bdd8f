"""`drnwm rollout` and `drnwm plan` end to end on a tiny synthetic-world dataset."""

import json

import pytest
import torch
from typer.testing import CliRunner

world = pytest.importorskip("drnwm.synthetic")

from drnwm.cli import build_app  # noqa: E402


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    world.generate_dataset(root, trajectories=3, frames=72, size=8, seed=0, test_fraction=0.34, progress=False)
    return root


def _run(args):
    res = CliRunner().invoke(build_app(), args)
    assert res.exit_code == 0, res.output + repr(res.exception)
    return res


@pytest.mark.parametrize("mode", ["ar", "anchor"])
def test_rollout_cli_oracle_writes_everything(dataset, tmp_path, mode):
    out = tmp_path / "out"
    _run(["rollout", "--checkpoint", "oracle", "--data", str(dataset), "--case", "0", "--horizon", "16s", "--mode", mode,
          "--out", str(out), "--schedule-out", str(tmp_path / "s.json")])
    assert len(list((out / "frames").glob("*.png"))) == 64
    assert (out / "rollout.gif").stat().st_size > 0 and (out / "strip.png").stat().st_size > 0
    sched = json.loads((tmp_path / "s.json").read_text())
    assert sched["mode"] == mode and sched["horizon"] == 64
    summary = json.loads((out / "summary.json").read_text())
    assert max(summary["pixel_mse_per_frame"]) < 0.01  # only JPEG loss between oracle and dataset


@pytest.mark.parametrize("fast", [False, True])
def test_rollout_cli_checkpoint(dataset, tmp_path, fast):
    models = pytest.importorskip("drnwm.models")
    cfg = models.cdit_config("CDiT-micro", input_size=8, in_channels=3)
    models.save_pretrained(models.ACDiT(models.ACDiTConfig(cdit=cfg)), tmp_path / "ckpt",
                           extra_config={"tokenizer": {"name": "pixel"}, "image_size": 8})
    out = tmp_path / "out"
    _run(["rollout", "--checkpoint", str(tmp_path / "ckpt"), "--data", str(dataset), "--horizon", "16s",
          "--mode", "anchor", "--chunk-context", "rolling", "--steps", "2", "--out", str(out)]
         + (["--fast"] if fast else []))
    assert len(list((out / "frames").glob("*.png"))) == 64
    notes = json.loads((out / "summary.json").read_text())["notes"]
    assert any("fast inference path" in n for n in notes) == fast


def test_rollout_cli_needs_one_world_model(dataset, tmp_path):
    res = CliRunner().invoke(build_app(), ["rollout", "--data", str(dataset), "--out", str(tmp_path)])
    assert res.exit_code != 0


def test_plan_cli_oracle(dataset, tmp_path):
    out = tmp_path / "plan"
    _run(["plan", "--checkpoint", "oracle", "--data", str(dataset), "--case", "0", "--planner", "cem", "--cost", "pixel",
          "--iterations", "1", "--out", str(out)])
    summary = json.loads((out / "summary.json").read_text())
    assert {"ate_m", "fde_m", "rpe_m", "ate_wp"} <= set(summary["planned"])
    plan, rand = summary["planned"], summary["random"]
    print(f"plan (oracle, CEM, 1 iteration): ATE {plan['ate_m']:.3f} FDE {plan['fde_m']:.3f} RPE {plan['rpe_m']:.3f} m; "
          f"random ATE {rand['ate_m']:.3f} FDE {rand['fde_m']:.3f} RPE {rand['rpe_m']:.3f} m")
    # measured: planned ATE 0.839 / FDE 0.958 / RPE 0.118 m, random 1.035 / 2.413 / 0.203 m (FDE 0.40x random)
    assert plan["fde_m"] < 1.5 and plan["fde_m"] < 0.6 * rand["fde_m"]
    assert plan["ate_m"] < 1.3 and plan["ate_m"] < rand["ate_m"] and plan["rpe_m"] < rand["rpe_m"]
    assert (out / "trajectories.png").is_file() and (out / "case_0000.json").is_file()
    _run(["plan", "--checkpoint", "oracle", "--data", str(dataset), "--case", "0", "--planner", "rank", "--cost", "pixel",
          "--out", str(tmp_path / "rank")])
    ranked = json.loads((tmp_path / "rank" / "summary.json").read_text())
    print(f"plan (oracle, rank): ATE {ranked['planned']['ate_m']:.3f} FDE {ranked['planned']['fde_m']:.3f} m; "
          f"random FDE {ranked['random']['fde_m']:.3f} m")
    # measured: ATE 0.789 / FDE 1.371 m (0.57x random)
    assert ranked["planned"]["fde_m"] < 2.0 and ranked["planned"]["fde_m"] < 0.8 * ranked["random"]["fde_m"]


def _index_dataset(tmp_path, rows):
    """A copy of the module's dataset layout with its own splits/test/rollout.pkl."""
    from drnwm.data.index import write_index

    root = tmp_path / "ds"
    world.generate_dataset(root, trajectories=2, frames=30, size=8, seed=1, test_fraction=0.5, progress=False)
    write_index(root / "splits" / "test" / "rollout.pkl", rows)
    from drnwm.data.gnm import GNMDataset

    return GNMDataset(root)


def test_rollout_index_rows_are_checked(tmp_path):
    from drnwm.errors import DataError
    from drnwm.rollout.cases import index_rows

    ds = _index_dataset(tmp_path / "a", [])
    traj = ds.trajectories()[0]
    ds = _index_dataset(tmp_path / "b", [(traj, 5, -3, 8), ("not_here", 5, -3, 8), (traj, 28, -3, 1)])
    with pytest.warns(UserWarning, match="1 of 3 rows name trajectories"):
        rows = index_rows(ds, horizon=8)
    assert rows == [(traj, 5)]  # t=28 cannot hold 8 future frames: skipped (documented), not an error
    bad = _index_dataset(tmp_path / "c", [(traj, 5, -3, 8), (traj, 500, -3, 8)])
    with pytest.raises(DataError, match="outside"):
        index_rows(bad, horizon=8)
    other = _index_dataset(tmp_path / "d", [("elsewhere_0", 5, -3, 8), ("elsewhere_1", 5, -3, 8)])
    with pytest.raises(DataError, match="none of its 2 rows"):
        index_rows(other, horizon=8)
    broken = _index_dataset(tmp_path / "e", [(traj, 5, -3, 8), ("broken", 5, -3, 8)])
    (broken.root / "broken").mkdir()  # a trajectory folder without traj_data.pkl: an error, not "missing"
    with pytest.raises(DataError, match="broken"):
        index_rows(broken, horizon=8)


def test_rollout_strip_is_labelled_and_readable(dataset, tmp_path):
    import imageio.v3 as iio

    from drnwm.rollout.outputs import strip_image

    out = tmp_path / "out"
    _run(["rollout", "--checkpoint", "oracle", "--data", str(dataset), "--horizon", "16s", "--out", str(out)])
    strip = iio.imread(out / "strip.png")
    assert strip.shape[0] >= 2 * 96 and strip.shape[1] >= 5 * 96  # 8 px frames enlarged to >= 96 px
    import json

    from drnwm.data.gnm import GNMDataset
    from drnwm.rollout.cases import load_cases
    from drnwm.rollout.oracle import OracleWorldModel
    from drnwm.rollout.rollout import rollout

    ds = GNMDataset(dataset)
    (case,) = load_cases(ds, 64, [0])
    res = rollout(OracleWorldModel.from_dir(dataset), case, "ar")
    plain, labelled = strip_image(res, labels=False), strip_image(res)
    assert labelled.shape[0] > plain.shape[0] and labelled.shape[1] > plain.shape[1]
    # the label margins hold dark text pixels (the row names, the "+1 s" column titles)
    assert (labelled[:14].min(-1) < 128).any() and (labelled[:, :64].min(-1) < 128).any()
    assert json.loads((out / "summary.json").read_text())["frames"] == 64


def test_plan_horizon_and_plan_compare(dataset, tmp_path):
    common = ["plan", "--checkpoint", "oracle", "--data", str(dataset), "--case", "0", "--case", "1", "--cost", "pixel",
              "--iterations", "1", "--horizon", "2s"]
    _run(common + ["--out", str(tmp_path / "a")])
    _run(common + ["--seed", "1", "--out", str(tmp_path / "b")])
    row = json.loads((tmp_path / "a" / "case_0000.json").read_text())
    assert len(row["trajectories"]["planned"]) == 1 + 8  # start + 2 s at 4 fps
    res = _run(["plan-compare", str(tmp_path / "a"), str(tmp_path / "b"), "--names", "seed0,seed1",
                "--out", str(tmp_path / "t4")])
    table = json.loads((tmp_path / "t4" / "table4_planning.json").read_text())
    assert table["n_cases"] == 2 and [r["name"] for r in table["rows"]] == ["seed0", "seed1"]
    a = [json.loads((tmp_path / "a" / f"case_000{i}.json").read_text())["planned"]["fde_m"] for i in (0, 1)]
    b = [json.loads((tmp_path / "b" / f"case_000{i}.json").read_text())["planned"]["fde_m"] for i in (0, 1)]
    assert table["rows"][1]["paired"]["fde_m"]["diff"] == pytest.approx(sum(b) / 2 - sum(a) / 2)
    assert "| seed1 |" in res.output
    # other cases than the baseline's: refused, not averaged
    _run(common[:7] + common[9:] + ["--out", str(tmp_path / "c")])  # case 0 only
    res = CliRunner().invoke(build_app(), ["plan-compare", str(tmp_path / "a"), str(tmp_path / "c"), "--out",
                                           str(tmp_path / "t4c")])
    assert res.exit_code != 0 and "other cases" in str(res.exception)
    res = CliRunner().invoke(build_app(), common + ["--horizon", "3", "--out", str(tmp_path / "d")])
    assert res.exit_code != 0 and "multiple" in str(res.exception) + res.output
