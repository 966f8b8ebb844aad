"""The output parser: accepted formats, every status, and the round trip with data/text.py's writers."""

from __future__ import annotations

import numpy as np
import pytest
from test_rewards_helpers import sample

from data.text import format_points, format_target, format_trajectory
from rewards.parse import STATUSES, parse_output

PTS = [(1.0, 0.0), (2.0, -0.25), (3.5, 0.5), (5.0, 1.0), (6.5, 1.75), (8.0, 2.5)]
TRAJ = "<trajectory>[(1.00, 0.00), (2.00, -0.25), (3.50, 0.50), (5.00, 1.00), (6.50, 1.75), (8.00, 2.50)]</trajectory>"


def test_round_trip_with_every_target_mode():
    s = sample(future=PTS, cot={"short": "Clear road. Meta-action: straight, keep speed.", "long": "A.\nB."})
    for mode in ("none", "short", "long"):
        p = parse_output(format_target(s, mode))
        assert p.status == "ok" and p.exact, mode
        np.testing.assert_array_equal(p.points, np.array(PTS))
        assert (p.think is None) == (mode == "none")
    assert parse_output(format_target(s, "short")).think == s.cot["short"]


@pytest.mark.parametrize(
    "text",
    [
        "<think>x</think>\n" + TRAJ,
        "<think>x</think>" + TRAJ + "<|im_end|>",
        "  <think>x</think>  \n\n " + TRAJ + " \n<|end|>\n",
        "<think>x</think>\n<trajectory> [ ( 1 , 0 ) ,(2,-0.25),( +3.5,0.5),(5.,1),(6.5, 1.75e0),(8,2.5) ] </trajectory>",
    ],
)
def test_tolerates_whitespace_signs_ints_and_eos(text):
    p = parse_output(text)
    assert p.status == "ok"
    np.testing.assert_allclose(p.points, np.array(PTS))


def test_text_around_tags_parses_but_is_not_exact():
    p = parse_output("Sure! <think>x</think>" + TRAJ + " Hope this helps.")
    assert p.status == "ok" and not p.exact
    assert not parse_output("<think>x</think> well " + TRAJ).exact


@pytest.mark.parametrize(
    "text,status",
    [
        (None, "not_text"),
        (b"<trajectory>", "not_text"),
        ("", "no_trajectory"),
        ("<think>only reasoning</think>", "no_trajectory"),
        ("<think>x" + TRAJ, "bad_structure"),  # think never closed
        ("x</think>" + TRAJ, "bad_structure"),
        ("<think>a</think><think>b</think>" + TRAJ, "bad_structure"),
        (TRAJ + TRAJ, "bad_structure"),
        (TRAJ + "<think>x</think>", "bad_structure"),  # swapped blocks
        ("<think>x" + TRAJ + "</think>", "bad_structure"),  # trajectory inside the think block
        ("</trajectory>[(1,2)]<trajectory>", "bad_structure"),
        ("<trajectory>[(1, 2), (3, 4)", "bad_structure"),  # truncated
        ("<trajectory>(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)</trajectory>", "bad_syntax"),  # no brackets
        ("<trajectory>[(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0),]</trajectory>", "bad_syntax"),
        ("<trajectory>[(1, 0, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "bad_syntax"),
        ("<trajectory>[(١, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "bad_syntax"),  # Arabic digit
        ("<trajectory>[(1, 0), (2, 0), (3, 0), (4, 0), (5, 0)]</trajectory>", "bad_count"),
        ("<trajectory>[(1, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0), (7, 0)]</trajectory>", "bad_count"),
        ("<trajectory>[]</trajectory>", "bad_count"),
        ("<trajectory>[(nan, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "non_finite"),
        ("<trajectory>[(1, -Infinity), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "non_finite"),
        ("<trajectory>[(1e999, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "non_finite"),
        ("<trajectory>[(1e5, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "out_of_range"),
        ("<trajectory>[(1000.01, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "out_of_range"),
        ("<trajectory>[(1000, 0), (2, 0), (3, 0), (4, 0), (5, 0), (6, 0)]</trajectory>", "ok"),
    ],
)
def test_statuses(text, status):
    p = parse_output(text)
    assert p.status == status
    assert status in STATUSES
    assert (p.points is not None) == (status == "ok")


def test_think_kept_when_only_the_trajectory_fails():
    p = parse_output("<think>Meta-action: left turn, stop.</think><trajectory>[(1, 2)]</trajectory>")
    assert p.status == "bad_count" and p.think == "Meta-action: left turn, stop."


def test_format_trajectory_negative_zero_and_rounding():
    p = parse_output(format_trajectory([(-0.001, 0.004), (1.234, -5.678)] + [(0, 0)] * 4))
    np.testing.assert_array_equal(p.points[:2], [[0.0, 0.0], [1.23, -5.68]])


def test_format_points_with_one_and_three_decimals():
    pts = [(-0.04, 0.0), (6.26, -1.25), (-12.0, 3.14159)]
    assert format_points(pts, 1) == "[(0.0, 0.0), (6.3, -1.2), (-12.0, 3.1)]"  # -0.04 -> 0.0, not -0.0
    assert format_points(pts, 3) == "[(-0.040, 0.000), (6.260, -1.250), (-12.000, 3.142)]"
    assert format_points(pts) == "[(-0.04, 0.00), (6.26, -1.25), (-12.00, 3.14)]"
    p = parse_output(format_trajectory(pts * 2, 1))
    np.testing.assert_array_equal(p.points[:3], [[0.0, 0.0], [6.3, -1.2], [-12.0, 3.1]])
    for bad in (0, 5):
        with pytest.raises(ValueError, match="decimals"):
            format_points(pts, bad)

