"""Trajectory metrics as the paper defines them, and CEM / ranking with the synthetic oracle."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from drnwm.planning.cem import (PRESETS, CEMConfig, actions_to_poses, cem_plan, prior_from_poses, random_plan,
                                rank_trajectories)
from drnwm.planning.costs import make_cost, pixel_mse
from drnwm.planning.metrics import ate, fde, rpe, trajectory_metrics
from drnwm.rollout.api import RolloutCase
from drnwm.data.actions import nwm_action
from drnwm.geometry.se2 import relative_pose


def test_metrics_match_the_paper_formulas():
    gt = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]])
    pred = torch.tensor([[1.0, 1.0], [2.0, 1.0], [3.0, 3.0]])
    assert float(ate(pred, gt)) == pytest.approx((1 + 1 + 3) / 3)
    assert float(fde(pred, gt)) == pytest.approx(3.0)
    # deltas: pred (1,0),(1,2) vs gt (1,0),(1,0): errors 0 and 2 over T-1 = 2 steps
    assert float(rpe(pred, gt)) == pytest.approx(1.0)
    m = trajectory_metrics(pred, gt, spacing=0.5)
    assert m["ate_wp"] == pytest.approx(m["ate_m"] / 0.5) and m["fde_wp"] == pytest.approx(6.0)
    assert trajectory_metrics(gt, gt)["ate_m"] == 0.0


def test_actions_to_poses_inverts_the_action_parametrisation():
    start = torch.tensor([1.0, 2.0, 0.5], dtype=torch.float64)
    acts = torch.tensor([[[-0.2, 0.05, 0.1], [-0.3, 0.0, -0.2]]], dtype=torch.float64)
    poses = actions_to_poses(start, acts, 0.25, 2)
    assert poses.shape == (1, 4, 3)
    chain = torch.cat([start[None], poses[0]])
    rec = nwm_action(relative_pose(chain[:-1], chain[1:]), 0.25)
    assert torch.allclose(rec, acts[0].repeat_interleave(2, 0), atol=1e-9)


@pytest.fixture(scope="module")
def world_setup():
    world_mod = pytest.importorskip("drnwm.synthetic")
    from drnwm.rollout.oracle import OracleWorldModel

    world = world_mod.World.from_seed(0)
    wm = OracleWorldModel.from_world(world, world_mod.default_camera(32))
    rng = np.random.default_rng(1)
    trajs = [torch.from_numpy(world.sample_trajectory(40, rng)) for _ in range(6)]
    return wm, trajs


def _case(wm, poses, t0=3, horizon=16):
    case = RolloutCase(wm.render(poses[t0 - 3:t0 + 1]), poses[t0 - 3:t0 + 1].clone(), poses[t0 + 1:t0 + 1 + horizon].clone())
    goal = wm.render(case.future_poses[-1:])[0]
    return case, goal


def test_cem_with_the_oracle_reaches_the_goal(world_setup):
    wm, trajs = world_setup
    prior = prior_from_poses(trajs[1:], 0.25)
    cfg = PRESETS["paper"]
    plans, rands = [], []
    for t0 in (3, 12, 20):
        case, goal = _case(wm, trajs[0], t0)
        plan = cem_plan(wm, case, goal, pixel_mse, prior, 0.25, replace(cfg, iterations=4))
        assert plan.poses.shape == (16, 3)
        plans.append(trajectory_metrics(plan.poses, case.future_poses, 0.25))
        rands.append(trajectory_metrics(random_plan(case, prior, 0.25, cfg, seed=1), case.future_poses, 0.25))
    plan_fde = np.mean([p["fde_m"] for p in plans])
    rand_fde = np.mean([r["fde_m"] for r in rands])
    print("CEM + oracle, planned FDE per case (t0 = 3, 12, 20): " + " / ".join(f"{p['fde_m']:.2f}" for p in plans)
          + f" m (mean {plan_fde:.2f} m); random prior mean {rand_fde:.2f} m")  # quoted in docs/rollout.md
    assert plan_fde < 0.5 * rand_fde
    assert plan_fde < 0.5  # metres, after 4 s of driving


def test_ranking_picks_the_true_trajectory(world_setup):
    wm, trajs = world_setup
    case, goal = _case(wm, trajs[0], 3)
    prior = prior_from_poses(trajs[1:], 0.25)
    cfg = CEMConfig(horizon=16, num_segments=4)
    others = torch.stack([random_plan(case, prior, 0.25, cfg, seed=s) for s in range(5)])
    cands = torch.cat([others[:2], case.future_poses[None], others[2:]])
    res = rank_trajectories(wm, case, cands, goal, pixel_mse)
    assert res.index == 2 and res.cost == 0.0


def test_costs():
    a, b = torch.zeros(2, 3, 8, 8), torch.ones(3, 8, 8)
    assert torch.allclose(make_cost("pixel")(a, b[None]), torch.ones(2))
    from drnwm.errors import ConfigError, MissingWeightsError

    with pytest.raises(ConfigError):
        make_cost("nope")
    with pytest.raises(MissingWeightsError):
        make_cost("lpips", lpips_backbone="/nonexistent/alexnet.pth")


def test_ar_candidates_at_nwms_1fps_step():
    """--step 4: an AR candidate of 16 frames is rolled out in 4 calls (NWM's 1 fps), and a step
    that misses the goal frame or is asked of another mode is refused."""
    from drnwm.errors import ConfigError
    from drnwm.planning.cem import candidate_schedule

    assert len(candidate_schedule("ar", 16, 4, 1).calls) == 16
    sched = candidate_schedule("ar", 16, 4, 4)
    assert [c.targets for c in sched.calls] == [[4], [8], [12], [16]]
    for bad in (("ar", 16, 4, 3), ("anchor", 16, 4, 4)):
        with pytest.raises(ConfigError, match="--step"):
            candidate_schedule(*bad)


@pytest.mark.parametrize("bad", ["0", "-1"])
def test_plan_refuses_nonpositive_iterations_in_one_line(bad, tmp_path):
    from typer.testing import CliRunner

    from drnwm.cli import build_app

    res = CliRunner().invoke(build_app(), ["plan", "--checkpoint", "oracle", "--data", str(tmp_path), "--cases", "1",
                                           "--iterations", bad, "--out", str(tmp_path / "o")])
    assert res.exit_code != 0 and "--iterations must be >= 1" in str(res.exception), res.output
