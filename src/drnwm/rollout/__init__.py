"""Rollouts: the world-model interface, schedules (ar / anchor), the oracle, model-backed world models."""

from drnwm.rollout.api import GenerationRequest, RolloutCase, RolloutResult, WorldModel
from drnwm.rollout.rollout import build_schedule, rollout, rollout_batch
from drnwm.rollout.schedule import ModelCall, RequestSpec, Schedule, anchor_schedule, ar_schedule, parse_horizon

__all__ = ["GenerationRequest", "RolloutCase", "RolloutResult", "WorldModel", "build_schedule", "rollout",
           "rollout_batch", "ModelCall", "RequestSpec", "Schedule", "anchor_schedule", "ar_schedule", "parse_horizon"]
