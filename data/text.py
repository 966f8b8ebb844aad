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

from .schema import COT_MODES, PlanningSample

THINK_OPEN, THINK_CLOSE = "<think>", "</think>"
TRAJ_OPEN, TRAJ_CLOSE = "<trajectory>", "</trajectory>"
IMAGE_PLACEHOLDER = "<image>"  # one per camera in the user message; the chat layer expands it to image tokens
DECISION_PREFIX = "Meta-action:"

# Kept short: every prompt carries it, and on a CPU each prompt token costs as much as a generated one.
SYSTEM_PROMPT = "You are a driving planner. Reason in <think></think>, then plan in <trajectory></trajectory>."
SYSTEM_PROMPT_NO_COT = "You are a driving planner. Plan in <trajectory></trajectory>."


def format_points(points: Sequence[Sequence[float]]) -> str:
    """[(x1, y1), (x2, y2), ...] with 2 decimals. -0.00 is written as 0.00."""
    return "[" + ", ".join(f"({_fmt(x)}, {_fmt(y)})" for x, y in points) + "]"


def _fmt(v: float) -> str:
    s = f"{v:.2f}"
    return "0.00" if s == "-0.00" else s


def format_trajectory(points: Sequence[Sequence[float]]) -> str:
    return f"{TRAJ_OPEN}{format_points(points)}{TRAJ_CLOSE}"


def format_decision(meta_action: dict[str, str]) -> str:
    return f"{DECISION_PREFIX} {meta_action['lateral']}, {meta_action['longitudinal']}."


def format_target(sample: PlanningSample, mode: str) -> str:
    """The assistant target for `mode` in {'none', 'short', 'long'}."""
    if mode not in COT_MODES:
        raise ValueError(f"cot mode {mode!r} is not one of {list(COT_MODES)}")
    traj = format_trajectory(sample.future)
    if mode == "none":
        return traj
    if mode not in sample.cot:
        raise ValueError(f"sample {sample.id}: has no '{mode}' CoT")
    return f"{THINK_OPEN}{sample.cot[mode]}{THINK_CLOSE}\n{traj}"


def format_user_prompt(sample: PlanningSample, with_images: bool = True) -> str:
    """The user message: one image placeholder per camera, the ego status, the command and the history.

    The history is listed newest first and ends the message, so its k-th point sits a fixed number of tokens
    before the k-th future waypoint the model writes (every point is the same run of tokens), and under constant
    velocity the k-th future point mirrors the k-th past one. Measured on the tiny preset (no-CoT model, 200 val
    samples): val NLL per target 72 -> 41 nats (train 43 -> 42, so a memorisation gap closed), L2 Avg 1.30 -> 1.20 m.
    With `with_images=False` the placeholders are left out: the no-image ablation sees only the text.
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
        f"Historical Trajectory (last 2 seconds, newest first): {format_points(sample.ego_history[::-1])}",
    ]
    return "\n".join(lines)
