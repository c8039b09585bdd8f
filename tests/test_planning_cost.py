"""What planning a case costs: world-model calls, frames predicted and wall time, per case in the
plan rows, in the eval planning section, in Table 4 and in `drnwm plan-compare`."""

import json

import pytest
import torch
from typer.testing import CliRunner

from drnwm.eval.tables import planning_table
from drnwm.planning.cem import ActionPrior, CEMConfig
from drnwm.planning.costs import pixel_mse
from drnwm.planning.evaluate import PLANNING_COST, cost_section, plan_case
from drnwm.rollout.api import RolloutCase, WorldModel

PRIOR = ActionPrior((0.5, 0.0, 0.0), (0.1, 0.1, 0.1))


class LastFrameWorldModel(WorldModel):
    """Predicts the last conditioning frame for every target (no network: only the calls matter)."""

    image_size = (8, 8)

    def __init__(self, max_batch=None):
        self.max_batch = max_batch
        self.notes = []

    def generate(self, requests, generator=None):
        return [r.context[-1:].expand(r.num_targets, -1, -1, -1).clone() for r in requests]


def _case(horizon=16):
    step = torch.tensor([0.1, 0.0, 0.0], dtype=torch.float64)
    poses = torch.cumsum(step.expand(4 + horizon, 3), 0)
    frames = torch.rand(4 + horizon, 3, 8, 8, generator=torch.Generator().manual_seed(0)) * 2 - 1
    return RolloutCase(frames[:4], poses[:4], poses[4:], gt_frames=frames[4:], traj="t0", time=3, case_id=0)


@pytest.mark.parametrize("rollout, ar_step, calls_per_iteration, frames_per_candidate",
                         [("ar", 4, 4, 4), ("ar", 1, 16, 16), ("anchor", 1, 1, 1), ("final", 1, 1, 1)])
def test_per_case_calls_are_what_the_schedule_implies(rollout, ar_step, calls_per_iteration, frames_per_candidate):
    """AR at step 4 over a 16-frame horizon is 4 sequential calls per candidate batch, the anchor
    jump one; every call carries all candidates of the iteration."""
    cfg = CEMConfig(num_samples=6, horizon=16, num_segments=4, topk=2, iterations=2, rollout=rollout, ar_step=ar_step)
    row = plan_case(LastFrameWorldModel(), _case(), pixel_mse, PRIOR, 0.25, cfg, final_cost=pixel_mse)
    assert row["wm_calls"] == cfg.iterations * calls_per_iteration  # the final_cost rollout is not counted
    assert row["wm_frames"] == cfg.iterations * cfg.num_samples * frames_per_candidate
    assert row["plan_wall_s"] > 0


def test_calls_count_the_batches_a_max_batch_splits_and_ranking():
    cfg = CEMConfig(num_samples=6, horizon=16, num_segments=4, topk=2, iterations=1, rollout="final")
    row = plan_case(LastFrameWorldModel(max_batch=4), _case(), pixel_mse, PRIOR, 0.25, cfg)
    assert (row["wm_calls"], row["wm_frames"]) == (2, 6)  # 6 candidates in batches of at most 4
    row = plan_case(LastFrameWorldModel(), _case(), pixel_mse, PRIOR, 0.25, cfg, planner="rank")
    assert (row["wm_calls"], row["wm_frames"]) == (1, 6)  # one call over every proposal


def test_eval_section_and_table4_show_the_cost_columns():
    rows_by_seed = [[{"wm_calls": 4, "wm_frames": 128, "plan_wall_s": 1.0},
                     {"wm_calls": 8, "wm_frames": 256, "plan_wall_s": 3.0}],
                    [{"wm_calls": 4, "wm_frames": 128, "plan_wall_s": 2.0},
                     {"wm_calls": 8, "wm_frames": 256, "plan_wall_s": 2.0}]]
    sec = cost_section(rows_by_seed)
    assert sec["wm_calls"] == {"mean": 6.0, "median": 6.0} and sec["plan_wall_s"]["mean"] == 2.0
    assert sec["per_case"]["wm_calls"] == [[4, 4], [8, 8]]  # [[seed values] per case]
    runs = [{"name": "ours", "protocols": {"planning": {"planning_cost": sec}}},
            {"name": "earlier run", "protocols": {"planning": {}}}]
    t = planning_table(runs)
    for label, _ in PLANNING_COST.values():
        assert f"{label} (mean / median)" in t.header
    assert t.rows[0][-3:] == ["6.0 / 6.0", "192.0 / 192.0", "2.00 / 2.00"]
    assert t.rows[1][-3:] == ["-", "-", "-"]
    assert "wm_calls_mean,wm_calls_median" in t.csv().splitlines()[0]


def test_plan_rows_and_plan_compare_report_the_cost(tmp_path):
    world = pytest.importorskip("drnwm.synthetic")
    from drnwm.cli import build_app

    data = tmp_path / "data"
    world.generate_dataset(data, trajectories=3, frames=72, size=8, seed=0, test_fraction=0.34, progress=False)
    common = ["plan", "--checkpoint", "oracle", "--data", str(data), "--case", "0", "--cost", "pixel",
              "--iterations", "1", "--horizon", "4s"]  # 16 frames
    for name, extra in (("ar4", ["--mode", "ar", "--step", "4"]), ("final", ["--mode", "final"])):
        res = CliRunner().invoke(build_app(), common + extra + ["--out", str(tmp_path / name)])
        assert res.exit_code == 0, res.output + repr(res.exception)
    ar = json.loads((tmp_path / "ar4" / "case_0000.json").read_text())
    assert ar["wm_calls"] == 4 and ar["wm_frames"] == 32 * 4  # the paper preset's 32 candidates
    summary = json.loads((tmp_path / "ar4" / "summary.json").read_text())
    assert summary["planning_cost"]["wm_calls"] == {"mean": 4, "median": 4}
    res = CliRunner().invoke(build_app(), ["plan-compare", str(tmp_path / "ar4"), str(tmp_path / "final"),
                                           "--out", str(tmp_path / "t4")])
    assert res.exit_code == 0, res.output + repr(res.exception)
    assert "WM calls / case (mean / median)" in res.output
    assert "| 4.0 / 4.0 | 128.0 / 128.0 |" in res.output and "| 1.0 / 1.0 | 32.0 / 32.0 |" in res.output
    table = json.loads((tmp_path / "t4" / "table4_planning.json").read_text())
    assert [r["planning_cost"]["wm_calls"]["mean"] for r in table["rows"]] == [4, 1]
