"""The one planning-evaluation loop, used by `drnwm plan` and by `drnwm eval --protocol planning`.

For each case: plan towards its goal image (the true frame at the planning horizon) with CEM, or
rank proposed trajectories, draw the random-action baseline from the prior, and score both against
the recorded path (ATE / FDE / RPE, `drnwm.planning.metrics`). Optionally `final_cost` scores the
plan's own predicted final frame against the goal (eval's LPIPS column).

What planning a case cost (`PLANNING_COST`, per case and summarised by `cost_summary`):
- `wm_calls`: WorldModel.generate calls the planner made. They run one after another, each on
  every candidate of a CEM iteration at once, so this is the planner's sequential depth: per
  iteration, the calls of the candidate schedule (1 for `final` / anchor, horizon / step for AR),
  more only when a world model's `max_batch` splits a call.
- `wm_frames`: frames those calls predicted (candidates x frames per candidate rollout x iterations).
- `plan_wall_s`: wall time of the planning (time.perf_counter), world model and cost included.
The scoring rollout of the chosen plan for `final_cost` is evaluation, not planning: none of the three
counts it.
"""

from __future__ import annotations

import statistics
import time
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
# What planning a case cost, per-case fields (module docstring): field -> (table label, digits)
PLANNING_COST = {"wm_calls": ("WM calls / case", 1), "wm_frames": ("Frames / case", 1),
                 "plan_wall_s": ("Wall s / case", 2)}
PLANNING_COST_NOTE = ("WM calls = world-model generate calls of the planner, run one after another (each over all "
                      "candidates of a CEM iteration: an anchor jump is one per iteration, an AR rollout horizon / "
                      "step); Frames = frames those calls predicted; Wall = wall time of planning one case. Cells: "
                      "mean / median over the cases (and seeds); the rollout that scores the chosen plan is not "
                      "counted.")


class CountingWorldModel:
    """A world model that counts what goes through it: `calls` (generate calls) and `frames`
    (frames they predicted); every other attribute is the wrapped world model's."""

    def __init__(self, world_model: WorldModel):
        self.world_model = world_model
        self.calls = 0
        self.frames = 0

    def generate(self, requests, generator=None):
        self.calls += 1
        self.frames += sum(r.num_targets for r in requests)
        return self.world_model.generate(requests, generator=generator)

    def __getattr__(self, name):
        return getattr(self.world_model, name)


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
    "trajectories" {"true", "planned", "random": [[x, y, yaw], ...] from the start pose},
    "wm_calls", "wm_frames", "plan_wall_s" (what the planning cost: module docstring), and
    "final_cost" when `final_cost` is given}."""
    if planner not in PLANNERS:
        raise ConfigError(f"planner must be cem or rank, got {planner!r}")
    if case.gt_frames is None:
        raise ConfigError(f"case {case.case_id} has no ground-truth frames: the goal image is its last one")
    goal = case.gt_frames[-1]
    counted = CountingWorldModel(wm)
    t0 = time.perf_counter()
    res = _plan(counted, case, goal, cost, prior, spacing, cfg, planner, proposals)
    wall = time.perf_counter() - t0
    rnd = random_plan(case, prior, spacing, cfg, seed=cfg.seed + 12345 + case.case_id)
    start = case.context_poses[-1].tolist()
    row = {"case": case.case_id, "traj": case.traj, "time": case.time, "cost": res.cost,
           "planned": trajectory_metrics(res.poses, case.future_poses, spacing),
           "random": trajectory_metrics(rnd, case.future_poses, spacing),
           "history": res.history, "wm_calls": counted.calls, "wm_frames": counted.frames, "plan_wall_s": wall,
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


def cost_summary(rows: Sequence[dict]) -> dict:
    """{field: {"mean", "median"} or None} over the cases for each of PLANNING_COST; None where a
    row lacks the field (a run planned before it was recorded)."""
    out = {}
    for name in PLANNING_COST:
        values = [r.get(name) for r in rows]
        ok = bool(values) and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
        out[name] = {"mean": sum(values) / len(values), "median": statistics.median(values)} if ok else None
    return out


def cost_section(rows_by_seed: Sequence[Sequence[dict]]) -> dict:
    """What planning cost in an eval run (results.json protocols.planning.planning_cost): the
    `cost_summary` over every (case, seed) planning, and "per_case": {field: [[seed values] per
    case]} (the rollout sections' per-case layout). rows_by_seed: `evaluate_planning`'s rows per
    seed, the same cases in the same order."""
    rows = [r for seed_rows in rows_by_seed for r in seed_rows]
    out = cost_summary(rows)
    n_cases = len(rows_by_seed[0]) if rows_by_seed else 0
    out["per_case"] = {name: [[seed_rows[i].get(name) for seed_rows in rows_by_seed] for i in range(n_cases)]
                       for name in PLANNING_COST}
    return out


def summarize(rows: Sequence[dict]) -> dict:
    """Mean of every trajectory metric over the cases, for the plan and the random baseline, and
    what planning cost ("planning_cost": `cost_summary`)."""
    if not rows:
        raise ConfigError("no planning case to summarise")
    keys = rows[0]["planned"].keys()
    means = {which: {k: sum(r[which][k] for r in rows) / len(rows) for k in keys} for which in ("planned", "random")}
    return {**means, "planning_cost": cost_summary(rows)}
