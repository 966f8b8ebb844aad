"""Meta-actions derived from a future trajectory: the one function the world and both converters use.

Rule set after GPT-Driver's `generate_meta_action` (REFERENCE.md §4), in the ego frame (x forward, y left):

Longitudinal, from step displacements d_k = |p_k - p_{k-1}| over the 0.5 s steps (p_0 = the origin):
  - stop        if the first and the last step displacement are both < STEP_DISP_EPS (0.5 m per step,
                i.e. 1 m/s; GPT-Driver's eps applied to displacement norms);
  - keep speed  if |d_last - d_first| < STEP_DISP_EPS;
  - accelerate / decelerate otherwise, by the sign of v_last - v_first.
Lateral, from the lateral offsets y_k of the valid future points:
  - straight          if every |y_k| < LANE_CHANGE_MIN (2.0 m);
  - left / right turn if the final |y| > TURN_MIN (4.0 m), by its sign;
  - left / right lane change otherwise, by the sign of the final y.
Masked (invalid) future points are ignored; with none valid the result is straight / keep speed.
"""

from __future__ import annotations

import math
from typing import Sequence

from .schema import DT

# GPT-Driver compares displacement norms over 0.5 s steps with eps = 0.5 m, i.e. 1.0 m/s. We keep their
# numbers on displacements so the published rule set is reproduced exactly.
STEP_DISP_EPS = 0.5  # m per 0.5 s step
LANE_CHANGE_MIN = 2.0  # m
TURN_MIN = 4.0  # m


def derive_meta_action(future: Sequence[Sequence[float]], mask: Sequence[int] | None = None) -> dict[str, str]:
    """{lateral, longitudinal} for a 6-point future (ego frame, 0.5 s steps)."""
    pts = [(0.0, 0.0)] + [(float(x), float(y)) for x, y in future]
    valid = [True] + [bool(m) for m in (mask if mask is not None else [1] * len(future))]
    n_valid = 0
    while n_valid + 1 < len(pts) and valid[n_valid + 1]:
        n_valid += 1  # steps are used up to the first masked one: later ones have no known predecessor
    if n_valid == 0:
        return {"lateral": "straight", "longitudinal": "keep speed"}
    disp = [math.dist(pts[k], pts[k - 1]) for k in range(1, n_valid + 1)]
    start, end = disp[0], disp[-1]
    if start < STEP_DISP_EPS and end < STEP_DISP_EPS:
        lon = "stop"
    elif abs(end - start) < STEP_DISP_EPS:
        lon = "keep speed"
    else:
        lon = "accelerate" if end > start else "decelerate"
    ys = [p[1] for p in pts[1 : n_valid + 1]]
    if all(abs(y) < LANE_CHANGE_MIN for y in ys):
        lat = "straight"
    elif abs(ys[-1]) > TURN_MIN:
        lat = "left turn" if ys[-1] > 0 else "right turn"
    else:
        lat = "left lane change" if ys[-1] > 0 else "right lane change"
    return {"lateral": lat, "longitudinal": lon}


def derive_command(future: Sequence[Sequence[float]], mask: Sequence[int] | None = None) -> str:
    """ST-P3 / UniAD high-level command: LEFT / RIGHT when the last valid lateral offset is >= 2 m that way."""
    ys = [float(p[1]) for p, m in zip(future, mask if mask is not None else [1] * len(future)) if m]
    if not ys:
        return "FORWARD"
    if ys[-1] >= LANE_CHANGE_MIN:
        return "LEFT"
    if ys[-1] <= -LANE_CHANGE_MIN:
        return "RIGHT"
    return "FORWARD"


__all__ = ["derive_meta_action", "derive_command", "STEP_DISP_EPS", "LANE_CHANGE_MIN", "TURN_MIN", "DT"]
