"""Quaternion conventions ([w, x, y, z], nuScenes' order) against matrices written out by hand."""

import math

import numpy as np
import pytest

from data.quaternion import EgoFrame, quat_to_matrix, quat_yaw, wrap_angle

H = math.sqrt(0.5)


def test_yaw_90_about_z():
    # [w, x, y, z] = [cos 45, 0, 0, sin 45]: x -> y, y -> -x.
    np.testing.assert_allclose(quat_to_matrix([H, 0, 0, H]), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    assert quat_yaw([H, 0, 0, H]) == pytest.approx(math.pi / 2, abs=1e-12)
    assert quat_yaw([0, 0, 0, 1]) == pytest.approx(math.pi, abs=1e-12)


def test_pitch_30_about_y_and_normalisation():
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    q = [2 * math.cos(math.radians(15)), 0, 2 * math.sin(math.radians(15)), 0]  # norm 2: normalised first
    np.testing.assert_allclose(quat_to_matrix(q), [[c, 0, s], [0, 1, 0], [-s, 0, c]], atol=1e-12)
    assert quat_yaw(q) == pytest.approx(0.0, abs=1e-12)
    with pytest.raises(ValueError):
        quat_to_matrix([0, 0, 0, 0])


def test_ego_frame_points_and_yaws():
    ego = EgoFrame([10, 20, 1], [H, 0, 0, -H])  # facing global -y
    # (10, 15) is 5 m ahead; (13, 20) is 3 m to the ego's left (left of -y is +x).
    np.testing.assert_allclose(ego.points(np.array([[10, 15, 0], [13, 20, 1]])), [[5, 0], [0, 3]], atol=1e-12)
    np.testing.assert_allclose(ego.yaws([[1, 0, 0, 0], [0, 0, 0, 1]]), [math.pi / 2, -math.pi / 2], atol=1e-12)


def test_wrap_angle():
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-0.25) == pytest.approx(-0.25)
