"""Cameras for the synthetic world: a pinhole front camera over the ground plane and an ego-centred BEV raster.

Both are drawn for a tiny ViT at about 112 px, so the cues are exaggerated on purpose: traffic lights, pedestrians and
brake lights have a minimum size in pixels and saturated colours. Output is deterministic for a scene.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass

import numpy as np
from PIL import Image, ImageDraw

from .geometry import box_corners
from .scenario import (
    EGO_CENTER_AHEAD,
    EGO_LENGTH,
    EGO_WIDTH,
    LANE_W,
    PED_SIZE,
    SIDEWALK_W,
    VEHICLE_SIZES,
    Scene,
)
from .sim import route_candidates

CAMERAS = ("CAM_FRONT", "BEV")
COLORS = {
    "car": (40, 90, 235), "truck": (235, 140, 30), "bus": (165, 60, 205), "construction_vehicle": (255, 205, 0),
    "trailer": (150, 90, 40), "pedestrian": (255, 40, 200),
}
LIGHT_RGB = {"red": (255, 25, 25), "yellow": (255, 215, 0), "green": (20, 235, 60)}
BRAKE_RGB = (255, 0, 0)
SKY, GRASS, ROAD, PAVEMENT = (140, 175, 215), (70, 110, 60), (85, 85, 90), (150, 150, 145)
WHITE, CENTRE_YELLOW = (240, 240, 240), (235, 190, 30)

# Front camera: mounted on the roof above the front axle, pitched down so the road fills the lower 55 %.
CAM_X, CAM_H, CAM_PITCH, CAM_FOV = 1.0, 1.6, math.radians(6.0), math.radians(60.0)
NEAR = 0.5
BEV_AHEAD = 55.0  # metres from the ego to the top edge; the ego sits at 75 % of the height
# Sideways the BEV is zoomed in 2x over forward (0.32 against 0.65 m/px at 112 px), so a 3.5 m lane is 11 px wide
# and "in my lane or the next one" is readable. Square pixels (36.7 m) gave lanes 5 px wide: a stage-1 model trained
# 200 steps on them scored the same with blank images as with real ones.
BEV_HALF_WIDTH = 18.0  # metres from the centre line of the raster to its side edges


def _png(img: Image.Image) -> bytes:
    buf = io.BytesIO()
    img.save(buf, format="PNG", compress_level=3)  # 6 makes files 15 % smaller at twice the time
    return buf.getvalue()


def _ground_strips(scene: Scene):
    """Ground polygons [(rgb, [N, 2] xy)] painted first, in order: pavements, carriageway, junction, turn lane."""
    s = np.arange(-12.0, 141.0, 2.0)
    right, left = scene.edges

    def strip(d0: float, d1: float, ss=s, path=None):
        path = path or scene.road
        x0, y0, _ = path.offset_points(ss, d0)
        x1, y1, _ = path.offset_points(ss, d1)
        return np.concatenate([np.stack([x0, y0], -1), np.stack([x1, y1], -1)[::-1]])

    out = [(PAVEMENT, strip(right - SIDEWALK_W, right)), (PAVEMENT, strip(left, left + SIDEWALK_W)),
           (ROAD, strip(right, left))]
    if scene.cross_x is not None:
        xc = scene.cross_x
        for half, rgb in ((LANE_W + SIDEWALK_W, PAVEMENT), (LANE_W, ROAD)):
            out.append((rgb, np.array([[xc - half, -70.0], [xc + half, -70.0], [xc + half, 70.0], [xc - half, 70.0]])))
    if scene.turn_radius is not None:
        route = route_candidates(scene, scene.ego_v)[0][0]
        ss = np.arange(scene.light.s_stop - 2, scene.light.s_stop + abs(scene.turn_radius) * 1.6 + 20, 1.0)
        out.append((ROAD, strip(-LANE_W / 2, LANE_W / 2, ss, route)))
    return out


def _markings(scene: Scene):
    """Lane lines [(rgb, dashed, [N, 2] xy)], broken across the junction."""
    s = np.arange(-12.0, 141.0, 1.0)
    keep = np.ones_like(s, bool)
    if scene.cross_x is not None:
        keep &= np.abs(s - scene.cross_x) > LANE_W
    right, left = scene.edges
    lines = [(WHITE, False, right), (WHITE, False, left)]
    offsets = sorted(scene.lanes)
    for (d0, dir0), (d1, dir1) in zip(offsets, offsets[1:]):
        mid = (d0 + d1) / 2
        lines.append((CENTRE_YELLOW, False, mid) if dir0 != dir1 else (WHITE, True, mid))
    out = []
    for rgb, dashed, d in lines:
        on = keep & ((np.floor(s / 3.0) % 3 == 0) if dashed else True)
        x, y, _ = scene.road.offset_points(s, d)
        out.append((rgb, on, np.stack([x, y], -1)))
    return out


@dataclass
class Layout:
    """The ground drawing of a scene, shared by every camera."""

    strips: list  # [(rgb, [N, 2] xy)]
    markings: list  # [(rgb, on [N], [N, 2] xy)]
    stop_bar: np.ndarray | None  # [4, 2]

    @classmethod
    def of(cls, scene: Scene) -> Layout:
        return cls(_ground_strips(scene), _markings(scene), _stop_bar(scene))


def _stop_bar(scene: Scene) -> np.ndarray | None:
    if scene.light is None:
        return None
    lo = min(d for d, dd in scene.lanes if dd > 0) - LANE_W / 2
    hi = max(d for d, dd in scene.lanes if dd > 0) + LANE_W / 2
    s0 = scene.light.s_stop
    return np.array([[s0 - 0.5, lo], [s0 + 0.5, lo], [s0 + 0.5, hi], [s0 - 0.5, hi]])


class FrontCamera:
    def __init__(self, size: int):
        self.size = size
        self.f = (size / 2) / math.tan(CAM_FOV / 2)
        c, s = math.cos(CAM_PITCH), math.sin(CAM_PITCH)
        # rows: camera right, down, forward, in the ego frame
        self.rot = np.array([[0.0, -1.0, 0.0], [-s, 0.0, -c], [c, 0.0, -s]])

    def to_cam(self, pts: np.ndarray) -> np.ndarray:
        """[N, 3] ego-frame points -> [N, 3] camera coordinates (right, down, forward)."""
        return (pts - np.array([CAM_X, 0.0, CAM_H])) @ self.rot.T

    def pix(self, cam: np.ndarray) -> np.ndarray:
        z = np.maximum(cam[:, 2], 1e-6)
        return np.stack([self.size / 2 + self.f * cam[:, 0] / z, self.size / 2 + self.f * cam[:, 1] / z], -1)

    def horizon(self) -> float:
        return self.size / 2 - self.f * math.tan(CAM_PITCH)

    def polygon(self, draw: ImageDraw.ImageDraw, xy: np.ndarray, rgb, z: float = 0.0) -> None:
        pts = np.concatenate([xy, np.full((len(xy), 1), z)], -1)
        cam = _clip_near(self.to_cam(pts))
        if len(cam) >= 3:
            draw.polygon([tuple(p) for p in self.pix(cam).round(1).tolist()], fill=rgb)

    def render(self, scene: Scene, brake: list[bool], layout: Layout | None = None) -> bytes:
        layout = layout or Layout.of(scene)
        n = self.size
        img = Image.new("RGB", (n, n), GRASS)
        draw = ImageDraw.Draw(img)
        draw.rectangle([0, 0, n, int(self.horizon())], fill=SKY)
        for rgb, xy in layout.strips:
            self.polygon(draw, xy, rgb)
        for rgb, on, xy in layout.markings:
            cam = self.to_cam(np.concatenate([xy, np.zeros((len(xy), 1))], -1))
            px = self.pix(cam)
            ok = on & (cam[:, 2] > NEAR)
            width = np.clip(self.f * 0.25 / np.maximum(cam[:, 2], NEAR), 1, 3).astype(int)
            for a, b in _runs(ok, width):
                draw.line([tuple(p) for p in px[a:b].tolist()], fill=rgb, width=int(width[a]))
        bar = layout.stop_bar
        if bar is not None:
            self.polygon(draw, bar, WHITE)
        objects = []  # (depth, draw function)
        for veh, br in zip(scene.vehicles, brake):
            objects.append(self._vehicle(veh, br))
        for p in scene.peds:
            objects.append(self._pedestrian(p))
        if scene.light is not None:
            objects.append(self._light(scene))
        for _, fn in sorted((o for o in objects if o is not None), key=lambda o: -o[0]):
            fn(draw)
        return _png(img)

    def _vehicle(self, veh, braking: bool):
        length, width, height = VEHICLE_SIZES[veh.category]
        x, y, yaw = (float(v) for v in veh.traj[0])
        foot = box_corners(np.array(x), np.array(y), np.array(yaw), length, width)  # [4, 2]
        pts = np.concatenate([np.concatenate([foot, np.zeros((4, 1))], -1),
                              np.concatenate([foot, np.full((4, 1), height)], -1)])
        cam = self.to_cam(pts)
        if (cam[:, 2] < NEAR).any():
            return None
        px = self.pix(cam)
        hull = _convex_hull(px)
        rgb = COLORS[veh.category]
        dark = tuple(int(c * 0.55) for c in rgb)

        def fn(draw):
            draw.polygon(hull, fill=rgb, outline=dark)
            if braking:
                rear = box_corners(np.array(x), np.array(y), np.array(yaw), length + 0.05, width * 0.8)[[1, 2]]
                r = max(1.0, self.size / 80)
                for cx, cy in rear:
                    q = self.to_cam(np.array([[cx, cy, 0.9]]))
                    if q[0, 2] > NEAR:
                        u, v = self.pix(q)[0]
                        rr = max(r, self.f * 0.25 / q[0, 2])
                        draw.rectangle([u - rr, v - rr, u + rr, v + rr], fill=BRAKE_RGB)

        return float(cam[:, 2].min()), fn

    def _pedestrian(self, p):
        x, y = float(p.traj[0, 0]), float(p.traj[0, 1])
        cam = self.to_cam(np.array([[x, y, 0.0], [x, y, PED_SIZE[2]]]))
        if (cam[:, 2] < NEAR).any():
            return None
        (u0, v0), (_, v1) = self.pix(cam)
        half = max(self.size / 75, self.f * PED_SIZE[1] / 2 / cam[0, 2])
        v1 = min(v1, v0 - 3 * half)  # keep a visible figure even far away

        def fn(draw):
            draw.rectangle([u0 - half, v1, u0 + half, v0], fill=COLORS["pedestrian"], outline=(90, 0, 60))

        return float(cam[0, 2]), fn

    def _light(self, scene: Scene):
        lanes = [d for d, dd in scene.lanes if dd > 0]
        # hung on the far side of the junction, where a driver waiting at the stop line can still see it
        s0 = scene.cross_x + LANE_W + 1.0
        pole, head = scene.edges[0] - 0.6, (min(lanes) + max(lanes)) / 2
        cam = self.to_cam(np.array([[s0, pole, 0.0], [s0, pole, 5.6], [s0, head, 5.6], [s0, head, 5.0]]))
        if (cam[:, 2] < NEAR).any():
            return None
        px = self.pix(cam)
        rgb = LIGHT_RGB[scene.light.state]
        r = max(self.size / 16, self.f * 0.5 / cam[3, 2])  # a disc of at least 14 px at 112 px: one ViT patch

        def fn(draw):
            w = max(1, int(self.f * 0.2 / cam[0, 2]))
            draw.line([tuple(px[0]), tuple(px[1]), tuple(px[2])], fill=(40, 40, 40), width=w)
            u, v = px[3]
            draw.rectangle([u - 1.5 * r, v - 1.5 * r, u + 1.5 * r, v + 1.5 * r], fill=(15, 15, 15))
            draw.ellipse([u - r, v - r, u + r, v + r], fill=rgb)

        return float(cam[3, 2]), fn


def _runs(on: np.ndarray, key: np.ndarray) -> list[tuple[int, int]]:
    """[a, b) index ranges of at least two consecutive points with `on` set and the same `key`.
    A run starting where only the key changed begins one point early, so the line has no hole there."""
    on = np.asarray(on, bool)
    same = np.r_[False, on[1:] & on[:-1] & (key[1:] == key[:-1])]
    starts = np.nonzero(on & ~same)[0]
    ends = np.nonzero(on & ~np.r_[same[1:], False])[0] + 1
    starts = np.where((starts > 0) & on[np.maximum(starts - 1, 0)], starts - 1, starts)
    return [(int(s), int(e)) for s, e in zip(starts, ends) if e - s >= 2]


def _clip_near(cam: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman clip of a polygon [N, 3] (camera coordinates) against the plane z = NEAR."""
    inside = cam[:, 2] >= NEAR
    if inside.all():
        return cam
    nxt = np.roll(cam, -1, axis=0)
    nxt_in = np.roll(inside, -1)
    denom = np.where(inside != nxt_in, nxt[:, 2] - cam[:, 2], 1.0)
    cut = cam + ((NEAR - cam[:, 2]) / denom)[:, None] * (nxt - cam)  # [N, 3] edge crossings
    # per edge: its start vertex if inside, then the crossing if the edge leaves or enters
    both = np.stack([cam, cut], 1)  # [N, 2, 3]
    keep = np.stack([inside, inside != nxt_in], 1)  # [N, 2]
    return both[keep]


def _convex_hull(px: np.ndarray) -> list[tuple[float, float]]:
    """Andrew's monotone chain on a handful of 2-D points."""
    pts = sorted(set(map(tuple, px.round(1).tolist())))
    if len(pts) < 3:
        return pts

    def cross(o, a, b):
        return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])

    lower, upper = [], []
    for p in pts:
        while len(lower) >= 2 and cross(lower[-2], lower[-1], p) <= 0:
            lower.pop()
        lower.append(p)
    for p in reversed(pts):
        while len(upper) >= 2 and cross(upper[-2], upper[-1], p) <= 0:
            upper.pop()
        upper.append(p)
    return lower[:-1] + upper[:-1]


class BEVCamera:
    def __init__(self, size: int):
        self.size = size
        self.res = BEV_AHEAD / (0.75 * size)  # metres per pixel, forward
        self.res_lat = 2 * BEV_HALF_WIDTH / size  # metres per pixel, sideways

    def px(self, xy: np.ndarray) -> list[tuple[float, float]]:
        col = self.size / 2 - xy[..., 1] / self.res_lat
        row = 0.75 * self.size - xy[..., 0] / self.res
        return [tuple(p) for p in np.stack([col, row], -1).round(1).tolist()]

    def render(self, scene: Scene, brake: list[bool], layout: Layout | None = None) -> bytes:
        layout = layout or Layout.of(scene)
        img = Image.new("RGB", (self.size, self.size), GRASS)
        draw = ImageDraw.Draw(img)
        for rgb, xy in layout.strips:
            draw.polygon(self.px(xy), fill=rgb)
        for rgb, on, xy in layout.markings:
            pts = self.px(xy)
            for a, b in _runs(on, np.ones(len(on), int)):
                draw.line(pts[a:b], fill=rgb, width=1)
        for veh, br in zip(scene.vehicles, brake):
            length, width, _ = VEHICLE_SIZES[veh.category]
            x, y, yaw = (np.array(float(v)) for v in veh.traj[0])
            rgb = COLORS[veh.category]
            draw.polygon(self.px(box_corners(x, y, yaw, length, width)), fill=rgb, outline=tuple(c // 2 for c in rgb))
            if br:
                rear = box_corners(x, y, yaw, length, width)[[1, 2]]
                draw.line(self.px(rear), fill=BRAKE_RGB, width=max(2, self.size // 50))
        bar = layout.stop_bar
        if bar is not None:
            # the light's state is painted as its stop line, over any queue, thick enough to read at 112 px
            wide = bar.copy()
            wide[[0, 3], 0] -= 2.0
            wide[[1, 2], 0] += 2.0
            draw.polygon(self.px(wide), fill=LIGHT_RGB[scene.light.state])
        r = max(1.5, self.size / 32)
        for p in scene.peds:
            (u, v), = self.px(p.traj[:1, :2])
            draw.ellipse([u - r, v - r, u + r, v + r], fill=COLORS["pedestrian"])
        ego = box_corners(np.array(EGO_CENTER_AHEAD), np.array(0.0), np.array(0.0), EGO_LENGTH, EGO_WIDTH)
        draw.polygon(self.px(ego), fill=(255, 255, 255), outline=(0, 0, 0))
        return _png(img)


def render_cameras(scene: Scene, brake: list[bool], cameras: tuple[str, ...], size: int) -> dict[str, bytes]:
    """PNG bytes per requested camera."""
    out = {}
    layout = Layout.of(scene)
    for cam in cameras:
        if cam == "CAM_FRONT":
            out[cam] = FrontCamera(size).render(scene, brake, layout)
        elif cam == "BEV":
            out[cam] = BEVCamera(size).render(scene, brake, layout)
        else:
            raise ValueError(f"unknown camera {cam!r}; choose from {list(CAMERAS)}")
    return out
