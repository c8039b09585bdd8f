"""CEM planning with a world model (NWM's planner, kept unchanged in the paper), and ranking of
externally proposed trajectories (the paper's NoMaD + world model mode).

Action sequences live in NWM's normalised per-step action units (`drnwm.data.actions`): a
sequence is `num_segments` actions, each held for `horizon / num_segments` frames; a held action is
the motion of one frame expressed in the robot's current frame, so poses are composed in SE(2)
frame by frame from the current pose. Each candidate is rolled out with the world model (by
default only its last frame, one jump from the observations, which is what the cost reads), the
last predicted frame is scored against the goal image, the top-k refit N(mu, sigma), repeat.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import torch
from tqdm.auto import tqdm

from drnwm.data.actions import from_nwm_action, nwm_action
from drnwm.errors import ConfigError
from drnwm.geometry.se2 import relative_pose, se2_compose
from drnwm.rollout.api import RolloutCase, WorldModel
from drnwm.rollout.rollout import build_schedule, rollout_batch
from drnwm.rollout.schedule import ModelCall, RequestSpec, Schedule


@dataclass(frozen=True)
class ActionPrior:
    """Per-step action distribution N(mu, sigma), (3,) each, in NWM's normalised units."""

    mu: tuple[float, float, float]
    sigma: tuple[float, float, float]
    source: str = ""


# nwm-reference.md ("Planning (CEM)"): NWM's per-dataset priors.
PRIORS = {
    "recon": ActionPrior((-0.1, 0.0, 0.0), (0.02, 0.1, 0.1), "NWM"),
    "tartan_drive": ActionPrior((0.5, 0.0, 0.0), (0.07, 0.1, 0.1), "NWM"),
    "scand": ActionPrior((-0.25, 0.0, 0.0), (0.04, 0.1, 0.1), "NWM"),
    "sacson": ActionPrior((-0.33, 0.0, 0.0), (0.03, 0.1, 0.1), "NWM"),
}
PRIORS["huron"] = PRIORS["sacson"]


def prior_from_poses(trajectories: list[torch.Tensor], spacing: float, source: str = "") -> ActionPrior:
    """Mean / std of the per-frame actions (normalised, `nwm_action`) of (T, 3) pose sequences."""
    acts = [nwm_action(relative_pose(p[:-1], p[1:]), spacing) for p in trajectories if len(p) >= 2]
    if not acts:
        raise ConfigError("no trajectory with 2 or more poses to fit an action prior on")
    a = torch.cat(acts).double()
    mu, sd = a.mean(0), a.std(0).clamp_min(1e-3)
    return ActionPrior(tuple(map(float, mu)), tuple(map(float, sd)), source or f"fitted on {len(acts)} trajectories")


def prior_from_dataset(dataset, split: str | None = "train", max_trajectories: int = 200) -> ActionPrior:
    """The synthetic world's prior (it has no NWM value): mean / std of the per-frame actions of
    the (training) trajectories - the same statistic NWM's numbers describe, fitted on the data."""
    trajs = dataset.trajectories(split)  # split None: every trajectory; a missing split is a DataError
    trajs = trajs[:max_trajectories]
    return prior_from_poses([dataset.poses(t) for t in trajs], dataset.config.metric_waypoint_spacing,
                            f"fitted on {len(trajs)} {split or 'all'} trajectories of {dataset.root.name}")


def get_prior(name: str, dataset=None) -> ActionPrior:
    if name in PRIORS:
        return PRIORS[name]
    if dataset is not None:
        return prior_from_dataset(dataset)
    raise ConfigError(f"no action prior for dataset {name!r}; known: {sorted(PRIORS)} (or give the dataset)")


@dataclass
class CEMConfig:
    num_samples: int = 32
    horizon: int = 16  # frames (4 fps)
    num_segments: int = 4  # actions per sequence, each held horizon / num_segments frames
    topk: int = 5
    iterations: int = 3
    min_sigma: float = 1e-3
    rollout: str = "final"  # final | ar | anchor: how candidates are rolled out before scoring
    seed: int = 0
    ar_step: int = 1  # AR rollouts: frames between calls (1 = NWM's 4 fps, 4 = its 1 fps at 4 Hz data)


# The paper: 32 samples over a 4 s horizon. NWM: 120 samples, top-5, 8 steps (2 s).
PRESETS = {
    "paper": CEMConfig(num_samples=32, horizon=16, num_segments=4, topk=5),
    "nwm": CEMConfig(num_samples=120, horizon=8, num_segments=8, topk=5),
}


def actions_to_poses(start: torch.Tensor, actions: torch.Tensor, spacing: float, frames_per_action: int) -> torch.Tensor:
    """start (3,), actions (S, A, 3) normalised -> world poses (S, A * frames_per_action, 3).

    Each action is one frame's motion in the current robot frame, applied `frames_per_action`
    times (composed in SE(2))."""
    deltas = from_nwm_action(actions.double(), spacing).repeat_interleave(frames_per_action, dim=1)
    pose = start.double().expand(actions.shape[0], 3)
    out = []
    for t in range(deltas.shape[1]):
        pose = se2_compose(pose, deltas[:, t])
        out.append(pose)
    return torch.stack(out, 1)


def final_frame_schedule(horizon: int, num_context: int = 4) -> Schedule:
    """One call: only frame `horizon`, conditioned on the observations (what the cost reads)."""
    obs = list(range(-num_context + 1, 1))
    return Schedule("anchor", horizon, num_context, [ModelCall("anchor", [RequestSpec([horizon], obs, None)])],
                    chunk_context="anchors", interval=horizon)


def candidate_schedule(mode: str, horizon: int, num_context: int, ar_step: int = 1) -> Schedule:
    """How a candidate is rolled out before its last frame is scored: only the calls that frame
    depends on (`Schedule.pruned`). In anchor mode that is the one anchor call for the horizon (the
    horizon is always an anchor), the same frame as `final`; AR keeps every `ar_step`-th frame."""
    if mode == "final":
        return final_frame_schedule(horizon, num_context)
    if ar_step != 1 and mode != "ar":
        raise ConfigError(f"--step {ar_step} applies to AR candidate rollouts (--mode ar) only")
    if mode == "ar" and horizon % ar_step:
        raise ConfigError(f"--step {ar_step}: the planning horizon of {horizon} frames is not a multiple of it, so "
                          "the AR rollout has no frame at the goal")
    return build_schedule(mode, horizon, num_context, step=ar_step, chunk_context="anchors").pruned({horizon})


def score_trajectories(world_model: WorldModel, case: RolloutCase, poses: torch.Tensor, goal: torch.Tensor, cost,
                       schedule: Schedule, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
    """poses (S, T, 3) world -> (cost (S,), last predicted frames (S, 3, H, W))."""
    cases = [replace(case, future_poses=poses[s], gt_frames=None, case_id=s) for s in range(poses.shape[0])]
    results = rollout_batch(world_model, cases, schedule, seed=seed)
    last = torch.stack([r.frame(schedule.horizon) for r in results])
    return cost(last, goal[None] if goal.ndim == 3 else goal).double().cpu(), last


@dataclass
class PlanResult:
    poses: torch.Tensor  # (T, 3) world poses of the chosen plan, frames 1..T
    actions: torch.Tensor | None  # (A, 3) normalised actions (CEM), None for ranking
    cost: float
    history: list[dict] = field(default_factory=list)
    index: int | None = None  # ranking: index of the chosen candidate


def cem_plan(world_model: WorldModel, case: RolloutCase, goal: torch.Tensor, cost, prior: ActionPrior,
             spacing: float, config: CEMConfig = CEMConfig(), progress: bool = False) -> PlanResult:
    """Plan `config.horizon` frames from the case's observations towards `goal` (3, H, W)."""
    if config.horizon % config.num_segments:
        raise ConfigError("CEM horizon must be a multiple of num_segments")
    if not 1 <= config.topk <= config.num_samples:
        raise ConfigError("CEM topk must be in [1, num_samples]")
    per = config.horizon // config.num_segments
    g = torch.Generator().manual_seed(config.seed)
    mu = torch.tensor(prior.mu, dtype=torch.float64).expand(config.num_segments, 3).clone()
    sigma = torch.tensor(prior.sigma, dtype=torch.float64).expand(config.num_segments, 3).clone()
    start = case.context_poses[-1]
    sched = candidate_schedule(config.rollout, config.horizon, case.num_context, config.ar_step)
    best = (float("inf"), None, None)
    history = []
    for it in tqdm(range(config.iterations), desc="CEM", disable=not progress):
        acts = mu + sigma * torch.randn(config.num_samples, config.num_segments, 3, generator=g, dtype=torch.float64)
        poses = actions_to_poses(start, acts, spacing, per)
        costs, _ = score_trajectories(world_model, case, poses, goal, cost, sched, seed=config.seed * 1000 + it)
        order = torch.argsort(costs)
        elite = acts[order[: config.topk]]
        mu = elite.mean(0)
        sigma = (elite.std(0) if config.topk > 1 else sigma).clamp_min(config.min_sigma)
        i0 = int(order[0])
        if float(costs[i0]) < best[0]:
            best = (float(costs[i0]), acts[i0], poses[i0])
        history.append({"iteration": it, "best_cost": float(costs[i0]), "mean_cost": float(costs.mean()),
                        "elite_cost": float(costs[order[: config.topk]].mean())})
    return PlanResult(poses=best[2], actions=best[1], cost=best[0], history=history)


def rank_trajectories(world_model: WorldModel, case: RolloutCase, candidates: torch.Tensor, goal: torch.Tensor,
                      cost, rollout: str = "final", seed: int = 0, ar_step: int = 1) -> PlanResult:
    """Score externally proposed trajectories (S, T, 3) world poses and pick the cheapest."""
    if candidates.ndim != 3 or candidates.shape[-1] != 3:
        raise ConfigError(f"candidates must be (S, T, 3) world poses, got {tuple(candidates.shape)}")
    sched = candidate_schedule(rollout, candidates.shape[1], case.num_context, ar_step)
    costs, _ = score_trajectories(world_model, case, candidates, goal, cost, sched, seed=seed)
    i = int(torch.argmin(costs))
    return PlanResult(poses=candidates[i], actions=None, cost=float(costs[i]), index=i,
                      history=[{"costs": [float(c) for c in costs]}])


def random_plan(case: RolloutCase, prior: ActionPrior, spacing: float, config: CEMConfig, seed: int = 0) -> torch.Tensor:
    """The random-action baseline: one sequence drawn from the prior, no world model. (T, 3)."""
    g = torch.Generator().manual_seed(seed)
    mu = torch.tensor(prior.mu, dtype=torch.float64)
    sd = torch.tensor(prior.sigma, dtype=torch.float64)
    acts = mu + sd * torch.randn(1, config.num_segments, 3, generator=g, dtype=torch.float64)
    return actions_to_poses(case.context_poses[-1], acts, spacing, config.horizon // config.num_segments)[0]
