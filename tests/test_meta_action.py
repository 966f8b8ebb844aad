"""Meta-action and command derivation: one hand-made trajectory per label, plus the edges of each threshold."""

import pytest

from data.meta_action import LANE_CHANGE_MIN, STEP_DISP_EPS, TURN_MIN, derive_command, derive_meta_action
from data.schema import LATERAL, LONGITUDINAL


def line(step: float, n: int = 6, y=lambda k: 0.0):
    return [[step * k, y(k)] for k in range(1, n + 1)]


def accel(d0: float, d_last: float):
    """x positions with step displacements going linearly from d0 to d_last."""
    disp = [d0 + (d_last - d0) * k / 5 for k in range(6)]
    out, x = [], 0.0
    for d in disp:
        x += d
        out.append([x, 0.0])
    return out


CASES = [
    (line(5.0), ("straight", "keep speed")),
    (accel(2.0, 5.0), ("straight", "accelerate")),
    (accel(5.0, 2.0), ("straight", "decelerate")),
    (line(0.1), ("straight", "stop")),
    (line(4.0, y=lambda k: 0.15 * k * k), ("left turn", "keep speed")),  # y = 5.4 m; last step 4.33 m vs 4.00 m
    (line(4.0, y=lambda k: -0.15 * k * k), ("right turn", "keep speed")),
    (line(4.0, y=lambda k: min(3.5, 0.7 * k)), ("left lane change", "keep speed")),  # ends at 3.5 m
    (line(4.0, y=lambda k: -min(3.5, 0.7 * k)), ("right lane change", "keep speed")),
]


@pytest.mark.parametrize("future,expected", CASES)
def test_every_label_by_hand(future, expected):
    got = derive_meta_action(future)
    assert (got["lateral"], got["longitudinal"]) == expected


def test_cases_cover_both_vocabularies():
    assert {c[1][0] for c in CASES} == set(LATERAL)
    assert {c[1][1] for c in CASES} == set(LONGITUDINAL)


def test_threshold_edges():
    # |end - start| just under / over eps per step
    assert derive_meta_action(accel(3.0, 3.0 + STEP_DISP_EPS - 0.01))["longitudinal"] == "keep speed"
    assert derive_meta_action(accel(3.0, 3.0 + STEP_DISP_EPS + 0.01))["longitudinal"] == "accelerate"
    # lateral: every |y| < 2 m is straight; the final |y| decides turn vs lane change at 4 m
    assert derive_meta_action(line(4.0, y=lambda k: LANE_CHANGE_MIN - 0.01))["lateral"] == "straight"
    assert derive_meta_action(line(4.0, y=lambda k: TURN_MIN))["lateral"] == "left lane change"
    assert derive_meta_action(line(4.0, y=lambda k: -TURN_MIN - 0.01))["lateral"] == "right turn"
    # a swerve that comes back: over 2 m once, final y small -> a lane change by the sign of the final y
    assert derive_meta_action(line(4.0, y=lambda k: [0, 1, 2.5, 1, 0.5, 0.2, -0.1][k]))["lateral"] == "right lane change"


def test_mask_stops_at_the_first_invalid_step():
    fut = line(5.0, y=lambda k: 0.0 if k <= 3 else 10.0)  # a jump after step 3
    assert derive_meta_action(fut, [1, 1, 1, 0, 1, 1]) == {"lateral": "straight", "longitudinal": "keep speed"}
    assert derive_meta_action(fut, [0] * 6) == {"lateral": "straight", "longitudinal": "keep speed"}
    assert derive_meta_action(fut)["lateral"] == "left turn"


def test_command_follows_the_stp3_rule():
    assert derive_command(line(4.0, y=lambda k: 2.0 * (k == 6))) == "LEFT"
    assert derive_command(line(4.0, y=lambda k: -2.0 * (k == 6))) == "RIGHT"
    assert derive_command(line(4.0, y=lambda k: 1.99 * (k == 6))) == "FORWARD"
    assert derive_command(line(4.0, y=lambda k: 5.0 * (k == 6)), [1, 1, 1, 1, 1, 0]) == "FORWARD"
    assert derive_command(line(4.0), [0] * 6) == "FORWARD"
