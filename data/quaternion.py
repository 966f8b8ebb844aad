"""Rigid transforms for the nuScenes readers: unit quaternions stored [w, x, y, z] (nuScenes' order).

Only what the converters need: quaternion -> rotation matrix, heading, and moving global poses into the frame of
the ego at the current keyframe (x forward, y left, z up). Pure numpy; shapes in the comments.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np


def quat_to_matrix(q: Sequence[float]) -> np.ndarray:
    """[w, x, y, z] -> [3, 3] rotation matrix. The quaternion is normalised first (tables store ~1e-9 drift)."""
    w, x, y, z = (float(c) for c in q)
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not n > 0.0:
        raise ValueError(f"quaternion {list(q)!r} has zero norm")
    w, x, y, z = w / n, x / n, y / n, z / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def yaw_of_matrix(rot: np.ndarray) -> float:
    """Heading of the body x axis projected on the ground plane, counter-clockwise from the frame's x axis."""
    return math.atan2(float(rot[1, 0]), float(rot[0, 0]))


def quat_yaw(q: Sequence[float]) -> float:
    return yaw_of_matrix(quat_to_matrix(q))


def wrap_angle(a: float) -> float:
    """Into [-pi, pi)."""
    return (a + math.pi) % (2 * math.pi) - math.pi


class EgoFrame:
    """The ego pose at one keyframe; maps global points and rotations into that ego's frame."""

    def __init__(self, translation: Sequence[float], rotation: Sequence[float]):
        self.t = np.asarray(translation, dtype=np.float64).reshape(3)  # [3] global position
        self.rot = quat_to_matrix(rotation)  # [3, 3] ego -> global
        self.yaw = yaw_of_matrix(self.rot)

    def points(self, global_xyz: np.ndarray) -> np.ndarray:
        """[N, 3] global -> [N, 2] ego-frame (x, y). The full 3-D inverse is applied, so road pitch is undone."""
        p = np.asarray(global_xyz, dtype=np.float64).reshape(-1, 3)
        return ((p - self.t) @ self.rot)[:, :2]  # row-vector form of R^T (p - t)

    def yaws(self, rotations: Sequence[Sequence[float]]) -> np.ndarray:
        """[N] yaw of each global rotation [w, x, y, z] relative to the ego heading, from R_ego^T R."""
        return self.heading_yaws(np.array([quat_to_matrix(q)[:, 0] for q in rotations]).reshape(-1, 3))

    def heading_yaws(self, headings: np.ndarray) -> np.ndarray:
        """[N, 3] global body-x unit vectors (first column of R) -> [N] yaw in this ego frame."""
        local = headings @ self.rot  # [N, 3] = (R_ego^T h)^T: the first column of R_ego^T R
        return np.arctan2(local[:, 1], local[:, 0])


__all__ = ["quat_to_matrix", "quat_yaw", "yaw_of_matrix", "wrap_angle", "EgoFrame"]
