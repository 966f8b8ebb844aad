"""Hand-built planning samples for the rewards / metrics / score tests (no tests of its own)."""

from __future__ import annotations

from data.schema import Agent, PlanningSample


def agent(category: str, length: float, width: float, steps: dict[int, tuple[float, float, float]], aid: str = "a"):
    """An agent present only at the future steps in `steps` ({t: (x, y, yaw)})."""
    fut = [list(steps[t]) if t in steps else None for t in range(6)]
    pose = list(next(iter(steps.values()))) if steps else [0.0, 0.0, 0.0]
    return Agent(id=aid, category=category, size=[length, width], pose=pose, future=fut)


def sample(
    sid: str = "s0",
    future=None,
    mask=None,
    agents=(),
    meta=("straight", "keep speed"),
    cot=None,
) -> PlanningSample:
    future = [[float(x), float(y)] for x, y in (future or [(2.0 * (t + 1), 0.0) for t in range(6)])]
    return PlanningSample(
        id=sid, scene="scene-0", images=[], ego_history=[[-8.0, 0.0], [-6.0, 0.0], [-4.0, 0.0], [-2.0, 0.0]],
        ego_status={"speed": 4.0, "accel": 0.0, "yaw_rate": 0.0}, command="FORWARD", future=future,
        future_mask=list(mask or [1] * 6), meta_action={"lateral": meta[0], "longitudinal": meta[1]},
        agents=list(agents), cot=dict(cot or {}),
    )
