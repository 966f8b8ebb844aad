"""Output parsing, the four GRPO rewards (and optional collision and cue terms) and the planning metrics.

numpy + shapely only: no torch."""

from .cli import IdReport, match_predictions, read_predictions, score_predictions
from .metrics import COLLISION_MODES, PROTOCOLS, planning_metrics, step_collisions
from .parse import STATUSES, Parsed, parse_many, parse_output, points_array
from .rewards import (
    ABLATIONS,
    COMPONENTS,
    RewardConfig,
    collision_penalty,
    compute_rewards,
    cue_reward,
    format_reward,
    meta_action_reward,
    parse_meta_action,
    reference_decisions,
    repetition_penalty,
    trajectory_reward,
)

__all__ = [
    "ABLATIONS", "COLLISION_MODES", "COMPONENTS", "IdReport", "PROTOCOLS", "Parsed", "RewardConfig", "STATUSES",
    "collision_penalty", "compute_rewards", "cue_reward", "format_reward", "match_predictions",
    "meta_action_reward", "parse_many", "parse_meta_action", "parse_output", "planning_metrics", "points_array",
    "read_predictions", "reference_decisions", "repetition_penalty", "score_predictions", "step_collisions",
    "trajectory_reward",
]
