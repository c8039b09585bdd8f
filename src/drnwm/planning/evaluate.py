"""The one planning-evaluation loop, used by `drnwm plan` and by `drnwm eval --protocol planning`.

For each case: plan towards its goal image (the true frame at the planning horizon) with CEM, or
rank proposed trajectories, draw the random-action baseline from the prior, and score both against
the recorded path (ATE / FDE / RPE, `drnwm.planning.metrics`). Optionally `final_cost` scores the
plan's own predicted final frame against the goal (eval's LPIPS column).
"""

from __future__ import annotations

from dataclasses import replace
from typing import Callable, Sequence

import torch
from tqdm.auto import tqdm

from drnwm.errors import ConfigError
from drnwm.geometry.se2 import se2_compose
from drnwm.planning.cem import (ActionPrior, CEMConfig, PlanResult, candidate_schedule, cem_plan, random_plan,
                                rank_trajectories)
from drnwm.planning.metrics import trajectory_metrics
from drnwm.rollout.api import RolloutCase, WorldModel
from drnwm.rollout.rollout import rollout_batch

PLANNERS = ("cem", "rank")


def _plan(wm: WorldModel, case: RolloutCase, goal: torch.Tensor, cost, prior: ActionPrior, spacing: float,
          cfg: CEMConfig, planner: str, proposals: dict | None) -> PlanResult:
    if planner == "cem":
        return cem_plan(wm, case, goal, cost, prior, spacing, cfg)
    start = case.context_poses[-1]
    if proposals and str(case.case_id) in proposals:
        rel = torch.tensor(proposals[str(case.case_id)], dtype=torch.float64)
        cand = se2_compose(start.expand_as(rel), rel)
    else:  # no proposals given: samples from the prior stand in for NoMaD's
        cand = torch.stack([random_plan(case, prior, spacing, cfg, seed=cfg.seed * 1000 + s)
                            for s in range(cfg.num_samples)])
    return rank_trajectories(wm, case, cand, goal, cost, cfg.rollout, cfg.seed, cfg.ar_step)


def plan_case(wm: WorldModel, case: RolloutCase, cost, prior: ActionPrior, spacing: float, cfg: CEMConfig, *,
              planner: str = "cem", proposals: dict | None = None,
              final_cost: Callable[[torch.Tensor, torch.Tensor], torch.Tensor] | None = None) -> dict:
    """One case -> {"case", "traj", "time", "cost", "planned", "random" (trajectory_metrics), "history",
    "trajectories" {"true", "planned", "random": [[x, y, yaw], ...] from the start pose}, and
    "final_cost" when `final_cost` is given}."""
    if planner not in PLANNERS:
        raise ConfigError(f"planner must be cem or rank, got {planner!r}")
    if case.gt_frames is None:
        raise ConfigError(f"case {case.case_id} has no ground-truth frames: the goal image is its last one")
    goal = case.gt_frames[-1]
    res = _plan(wm, case, goal, cost, prior, spacing, cfg, planner, proposals)
    rnd = random_plan(case, prior, spacing, cfg, seed=cfg.seed + 12345 + case.case_id)
    start = case.context_poses[-1].tolist()
    row = {"case": case.case_id, "traj": case.traj, "time": case.time, "cost": res.cost,
           "planned": trajectory_metrics(res.poses, case.future_poses, spacing),
           "random": trajectory_metrics(rnd, case.future_poses, spacing),
           "history": res.history,
           "trajectories": {"true": [start] + case.future_poses.tolist(),
                            "planned": [start] + res.poses.tolist(),
                            "random": [start] + rnd.tolist()}}
    if final_cost is not None:
        sched = candidate_schedule(cfg.rollout, cfg.horizon, case.num_context, cfg.ar_step)
        out = rollout_batch(wm, [replace(case, future_poses=res.poses, gt_frames=None)], sched, seed=cfg.seed)[0]
        row["final_cost"] = float(final_cost(out.frame(cfg.horizon)[None], goal[None])[0])
    return row


def evaluate_planning(wm: WorldModel, cases: Sequence[RolloutCase], cost, prior: ActionPrior, spacing: float,
                      cfg: CEMConfig, *, planner: str = "cem", proposals: dict | None = None, final_cost=None,
                      progress: bool = False, desc: str = "plan", on_row: Callable[[dict], None] | None = None
                      ) -> list[dict]:
    """`plan_case` for every case (a progress bar per case when `progress`); `on_row(row)` is called
    as each case finishes (the CLI writes it to disk)."""
    rows = []
    bar = tqdm(cases, desc=desc, disable=not progress, unit="case")
    for case in bar:
        row = plan_case(wm, case, cost, prior, spacing, cfg, planner=planner, proposals=proposals,
                        final_cost=final_cost)
        bar.set_postfix(fde_m=f"{row['planned']['fde_m']:.2f}")
        if on_row is not None:
            on_row(row)
        rows.append(row)
    return rows


def summarize(rows: Sequence[dict]) -> dict:
    """Mean of every trajectory metric over the cases, for the plan and the random baseline."""
    if not rows:
        raise ConfigError("no planning case to summarise")
    keys = rows[0]["planned"].keys()
    return {which: {k: sum(r[which][k] for r in rows) / len(rows) for k in keys} for which in ("planned", "random")}
