"""Planning with a world model: CEM, ranking of proposed trajectories, ATE / FDE / RPE."""

from drnwm.planning.cem import PRESETS, ActionPrior, CEMConfig, cem_plan, rank_trajectories
from drnwm.planning.metrics import ate, fde, rpe, trajectory_metrics

__all__ = ["PRESETS", "ActionPrior", "CEMConfig", "cem_plan", "rank_trajectories", "ate", "fde", "rpe",
           "trajectory_metrics"]
