"""Planar geometry for the synthetic world: arc-length-sampled paths, Frenet offsets, oriented boxes.

Everything is in the ego frame at the current time (x forward, y left, metres, yaw counter-clockwise from x).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PATH_DS = 0.5  # m between path samples; projections refine linearly between samples


@dataclass
class Path:
    """A planar curve sampled every PATH_DS metres of arc length. `s` may start below 0 (the past)."""

    s: np.ndarray  # [N] arc length, increasing
    x: np.ndarray  # [N]
    y: np.ndarray  # [N]
    yaw: np.ndarray  # [N] unwrapped heading
    kappa: np.ndarray  # [N] signed curvature, positive = turning left

    def pose(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, y, yaw) at arc length s; linear interpolation, clamped at the ends."""
        return (np.interp(s, self.s, self.x), np.interp(s, self.s, self.y), np.interp(s, self.s, self.yaw))

    def curvature(self, s: np.ndarray | float) -> np.ndarray:
        return np.interp(s, self.s, self.kappa)

    def offset_points(self, s: np.ndarray, d: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Points at lateral offset d (left positive) from the curve at arc length s, and the curve heading."""
        x, y, yaw = self.pose(s)
        return x - d * np.sin(yaw), y + d * np.cos(yaw), yaw

    def project(self, px: np.ndarray, py: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Arc length and signed lateral offset (left positive) of points [...] onto the curve."""
        pts = np.stack([np.asarray(px, float), np.asarray(py, float)], -1)  # [..., 2]
        flat = pts.reshape(-1, 2)
        # coarse nearest sample on every 4th point, then the exact nearest among its 9 neighbours
        cx, cy = self.x[::4], self.y[::4]
        i0 = 4 * np.argmin((flat[:, None, 0] - cx[None]) ** 2 + (flat[:, None, 1] - cy[None]) ** 2, axis=1)
        cand = np.clip(i0[:, None] + np.arange(-4, 5)[None], 0, len(self.x) - 1)  # [M, 9]
        d2 = (flat[:, None, 0] - self.x[cand]) ** 2 + (flat[:, None, 1] - self.y[cand]) ** 2
        i = cand[np.arange(len(flat)), np.argmin(d2, axis=1)]
        c, s_ = np.cos(self.yaw[i]), np.sin(self.yaw[i])
        dx, dy = flat[:, 0] - self.x[i], flat[:, 1] - self.y[i]
        along = dx * c + dy * s_
        lat = -dx * s_ + dy * c
        return (self.s[i] + along).reshape(pts.shape[:-1]), lat.reshape(pts.shape[:-1])


def path_from_segments(segments: list[tuple[float, float]], s_start: float, ds: float = PATH_DS) -> Path:
    """Integrate constant-curvature segments [(length, kappa), ...] exactly, then move the frame so that the
    point at arc length 0 is the origin with heading 0 (the ego pose now)."""
    n = [max(1, int(round(length / ds))) for length, _ in segments]
    kap = np.concatenate([np.full(k, kk) for k, (_, kk) in zip(n, segments)])  # [M] per step
    step = np.concatenate([np.full(k, length / k) for k, (length, _) in zip(n, segments)])
    yaw = np.concatenate([[0.0], np.cumsum(kap * step)])
    y0, y1 = yaw[:-1], yaw[1:]
    straight = np.abs(kap) < 1e-9
    safe_k = np.where(straight, 1.0, kap)
    # Exact chord of an arc; the straight case is its limit.
    dx = np.where(straight, step * np.cos(y0), (np.sin(y1) - np.sin(y0)) / safe_k)
    dy = np.where(straight, step * np.sin(y0), (np.cos(y0) - np.cos(y1)) / safe_k)
    x = np.concatenate([[0.0], np.cumsum(dx)])
    y = np.concatenate([[0.0], np.cumsum(dy)])
    s = s_start + np.concatenate([[0.0], np.cumsum(step)])
    kappa = np.concatenate([kap, kap[-1:]])
    return _reanchor(Path(s, x, y, yaw, kappa))


def _reanchor(p: Path) -> Path:
    x0, y0, yaw0 = (float(v) for v in p.pose(0.0))
    c, s_ = math.cos(-yaw0), math.sin(-yaw0)
    dx, dy = p.x - x0, p.y - y0
    return Path(p.s, c * dx - s_ * dy, s_ * dx + c * dy, p.yaw - yaw0, p.kappa)


def path_from_points(x: np.ndarray, y: np.ndarray, s0_at: int) -> Path:
    """A path through dense points; arc length is measured so that point index `s0_at` is at s = 0."""
    seg = np.hypot(np.diff(x), np.diff(y))
    s = np.concatenate([[0.0], np.cumsum(seg)])
    s = s - s[s0_at]
    yaw = np.unwrap(np.arctan2(np.gradient(y), np.gradient(x)))
    kappa = np.gradient(yaw) / np.maximum(np.gradient(s), 1e-9)
    return Path(s, x, y, yaw, kappa)


def offset_path(ref: Path, d: np.ndarray) -> Path:
    """The curve at per-sample lateral offset d [N] from `ref`; arc length re-measured, 0 kept at ref's s = 0."""
    x, y, _ = ref.offset_points(ref.s, d)
    return path_from_points(x, y, int(np.argmin(np.abs(ref.s))))


def box_corners(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, length: float, width: float) -> np.ndarray:
    """Corners [..., 4, 2] of boxes centred at (x, y), counter-clockwise from the front-left."""
    c, s_ = np.cos(yaw)[..., None], np.sin(yaw)[..., None]
    lx = np.array([0.5, -0.5, -0.5, 0.5]) * length
    ly = np.array([0.5, 0.5, -0.5, -0.5]) * width
    return np.stack([x[..., None] + c * lx - s_ * ly, y[..., None] + s_ * lx + c * ly], -1)


def boxes_overlap(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Separating-axis test for convex quads a, b [..., 4, 2] (broadcast). True where they intersect."""
    a, b = np.broadcast_arrays(a, b)
    edges = np.concatenate([np.roll(a, -1, axis=-2) - a, np.roll(b, -1, axis=-2) - b], -2)  # [..., 8, 2]
    normals = np.stack([-edges[..., 1], edges[..., 0]], -1)
    pa = np.einsum("...nd,...kd->...nk", normals, a)  # [..., 8, 4] projections on every axis
    pb = np.einsum("...nd,...kd->...nk", normals, b)
    separated = (pa.max(-1) < pb.min(-1)) | (pb.max(-1) < pa.min(-1))  # [..., 8]
    return ~separated.any(-1)
