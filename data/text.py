"""The one owner of the text formats that prompts write and rewards parse.

Assistant targets come in three forms:
  none:  <trajectory>[(x1, y1), ..., (x6, y6)]</trajectory>
  short: <think>{one or two sentences ending in the decision line}</think>\n<trajectory>[...]</trajectory>
  long:  <think>{five domains, then the decision line}</think>\n<trajectory>[...]</trajectory>

The decision line states the meta-action as `Meta-action: {lateral}, {longitudinal}.` using the vocabularies in
`data.schema`. `rewards` parses exactly this, so change both together (the round-trip tests pin it).
"""

from __future__ import annotations

from typing import Sequence

from .baselines import constant_velocity
from .schema import COT_MODES, PlanningSample

THINK_OPEN, THINK_CLOSE = "<think>", "</think>"
TRAJ_OPEN, TRAJ_CLOSE = "<trajectory>", "</trajectory>"
IMAGE_PLACEHOLDER = "<image>"  # one per camera in the user message; the chat layer expands it to image tokens
DECISION_PREFIX = "Meta-action:"

# Kept short: every prompt carries it, and on a CPU each prompt token costs as much as a generated one.
SYSTEM_PROMPT = "You are a driving planner. Reason in <think></think>, then plan in <trajectory></trajectory>."
SYSTEM_PROMPT_NO_COT = "You are a driving planner. Plan in <trajectory></trajectory>."


# Digits after the point in every waypoint a planner reads (the history) and writes (the plan). GPT-Driver writes 2,
# and so do all presets; a checkpoint records its own (`vlm.VLMConfig.waypoint_decimals`). One decimal was tried on
# tiny-vision and not kept (docs/EXPERIMENTS.md, "Tried and not kept: one decimal").
WAYPOINT_DECIMALS = 2
MAX_WAYPOINT_DECIMALS = 4


def format_points(points: Sequence[Sequence[float]], decimals: int = WAYPOINT_DECIMALS) -> str:
    """[(x1, y1), (x2, y2), ...] with `decimals` digits after the point. -0.00 is written as 0.00."""
    if not 1 <= decimals <= MAX_WAYPOINT_DECIMALS:
        raise ValueError(f"waypoint decimals must be 1 to {MAX_WAYPOINT_DECIMALS}, got {decimals}")
    return "[" + ", ".join(f"({_fmt(x, decimals)}, {_fmt(y, decimals)})" for x, y in points) + "]"


def _fmt(v: float, decimals: int) -> str:
    s = f"{v:.{decimals}f}"
    return s[1:] if s.startswith("-") and not s.strip("-0.") else s


def format_trajectory(points: Sequence[Sequence[float]], decimals: int = WAYPOINT_DECIMALS) -> str:
    return f"{TRAJ_OPEN}{format_points(points, decimals)}{TRAJ_CLOSE}"


def format_decision(meta_action: dict[str, str]) -> str:
    return f"{DECISION_PREFIX} {meta_action['lateral']}, {meta_action['longitudinal']}."


def format_target(sample: PlanningSample, mode: str, decimals: int = WAYPOINT_DECIMALS) -> str:
    """The assistant target for `mode` in {'none', 'short', 'long'}."""
    if mode not in COT_MODES:
        raise ValueError(f"cot mode {mode!r} is not one of {list(COT_MODES)}")
    traj = format_trajectory(sample.future, decimals)
    if mode == "none":
        return traj
    if mode not in sample.cot:
        raise ValueError(f"sample {sample.id}: has no '{mode}' CoT")
    return f"{THINK_OPEN}{sample.cot[mode]}{THINK_CLOSE}\n{traj}"


def format_user_prompt(sample: PlanningSample, with_images: bool = True, decimals: int = WAYPOINT_DECIMALS,
                       cv_plan: bool = False) -> str:
    """The user message: one image placeholder per camera, the ego status, the command and the history; with
    `cv_plan`, then the constant-velocity plan (`data.baselines.constant_velocity`, the last history step repeated).

    The history is listed newest first and ends the message (but for the constant-velocity plan), so its k-th
    point sits a fixed number of tokens before the k-th future waypoint the model writes (every point is the same
    run of tokens), and under constant velocity the k-th future point mirrors the k-th past one. Measured on the
    tiny preset (no-CoT model, 200 val samples): val NLL per target 72 -> 41 nats (train 43 -> 42, so a
    memorisation gap closed), L2 Avg 1.30 -> 1.20 m.
    With `with_images=False` the placeholders are left out: the no-image ablation sees only the text.

    The constant-velocity plan is a function of the history, so it adds no information; it spares a small LM the
    arithmetic of extrapolating it, which a model trained from random weights in minutes does not learn
    (docs/EXPERIMENTS.md, "The constant-velocity plan in the prompt"). The plan's k-th point then sits a fixed
    number of tokens before the k-th waypoint of a no-CoT answer.
    """
    st = sample.ego_status
    lines = []
    if with_images:
        lines += [f"{im['camera']}: {IMAGE_PLACEHOLDER}" for im in sample.images]
    lines += [
        "Ego-States:",
        f"- Velocity: {st['speed']:.2f} m/s",
        f"- Acceleration: {st['accel']:.2f} m/s^2",
        f"- Yaw rate: {st['yaw_rate']:.3f} rad/s",
        f"Mission Goal: {sample.command}",
        f"Historical Trajectory (last 2 seconds, newest first): {format_points(sample.ego_history[::-1], decimals)}",
    ]
    if cv_plan:
        lines.append(f"Constant-velocity plan: {format_points(constant_velocity(sample), decimals)}")
    return "\n".join(lines)
