"""Motion: IDM for every vehicle, straight-line walkers, and the rule-based ego expert with its safety check.

Everything is integrated at SIM_DT for HORIZON seconds; samples are taken every 0.5 s. The expert tries candidate
paths in a fixed order (e.g. change left, change right, keep lane), runs IDM along each against everything that
projects into its corridor, and keeps the first plan whose ego box never overlaps an agent box.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .geometry import Path, box_corners, boxes_overlap, offset_path, path_from_segments
from .scenario import (
    EGO_CENTER_AHEAD,
    EGO_FRONT,
    EGO_LENGTH,
    EGO_WIDTH,
    LANE_W,
    PAST,
    PED_SIZE,
    Scene,
)

SIM_DT = 0.1
N_SIM = 31  # 0.0 ... 3.0 s
EVERY = 5  # sim steps per 0.5 s sample
A_MIN, A_MAX = -6.0, 3.0  # hard bounds on longitudinal acceleration, m/s^2
KAPPA_MAX = 1 / 6.5  # the tightest route (a right turn) has radius >= 7 m
# IDM (Treiber et al.): comfortable acceleration and braking, time headway, standstill gaps, exponent
IDM_A, IDM_B, IDM_T, IDM_S0, IDM_S0_LINE, IDM_DELTA = 1.8, 2.5, 1.2, 2.5, 1.0, 4.0
A_LAT = 3.0  # m/s^2 lateral acceleration the expert accepts in curves
CURVE_PLAN_B = 2.0  # m/s^2 the desired-speed profile assumes when braking into a curve
CURVE_BRAKE_MAX = 4.0  # m/s^2 the expert may brake to get back under the curve speed
YELLOW_STOP_DECEL = 4.0  # stop for a yellow light if this deceleration (or less) suffices
CREEP_GAP = 3.0  # m beyond the standstill gap within which a stopped vehicle stays stopped
SAFETY_MARGIN = 0.3  # the expert's check inflates its box by this much on each side


@dataclass
class Plan:
    path: Path
    sigma: np.ndarray  # [N_SIM] arc length along `path`
    v: np.ndarray  # [N_SIM]
    lane_change: int  # 0, +1 left, -1 right

    def poses(self) -> np.ndarray:
        """[N_SIM, 3] x, y, yaw of the ego reference point."""
        return np.stack(self.path.pose(self.sigma), -1)


def idm_accel(v: float, v_des: float, obstacles: list[tuple[float, float, float]]) -> float:
    """IDM acceleration for speed v with obstacles [(gap m, closing speed m/s, standstill gap m)], clamped."""
    if v < 0.05 and any(gap < s0 + CREEP_GAP for gap, _, s0 in obstacles):
        return 0.0  # standing close behind something: wait instead of IDM's creep up to s0
    if v_des < 0.1:
        free = -IDM_B if v > 0 else 0.0
    elif v <= v_des:
        free = IDM_A * (1 - (v / v_des) ** IDM_DELTA)
    else:  # above the desired speed (a curve ahead): track it within ~0.6 s instead of IDM's quartic blow-up
        free = max(-CURVE_BRAKE_MAX, (v_des - v) / 0.6)
    inter = 0.0
    for gap, dv, s0 in obstacles:
        s_star = s0 + max(0.0, v * IDM_T + v * dv / (2 * math.sqrt(IDM_A * IDM_B)))
        inter = min(inter, -IDM_A * (s_star / max(gap, 0.05)) ** 2)
    return min(A_MAX, max(A_MIN, free + inter))


def _step(u: float, v: float, a: float) -> tuple[float, float]:
    """Ballistic update that never reverses: a vehicle that would pass 0 m/s stops where it reaches it."""
    v_new = v + a * SIM_DT
    if v_new < 0:
        return u + v * v / (2 * -a) if a < 0 else u, 0.0
    return u + (v + v_new) / 2 * SIM_DT, v_new


def _on_road(scene: Scene, d: np.ndarray) -> np.ndarray:
    right, left = scene.edges
    return (d > right) & (d < left)


def simulate_agents(scene: Scene) -> None:
    """Fill traj/speed of every vehicle and pedestrian. Leaders are simulated before their followers."""
    t = np.arange(N_SIM) * SIM_DT
    for p in scene.peds:
        x = p.x + np.cos(p.heading) * p.speed * t
        y = p.y + np.sin(p.heading) * p.speed * t
        p.traj = np.stack([x, y, np.full(N_SIM, p.heading)], -1)
    ped_sd = []  # per pedestrian: (s [T], d [T], on the carriageway [T]) along the road reference
    for p in scene.peds:
        sp, dp = scene.road.project(p.traj[:, 0], p.traj[:, 1])
        ped_sd.append((sp, dp, _on_road(scene, dp)))
    order = sorted(scene.vehicles, key=lambda v: (v.lane, -scene.lanes[v.lane][1] * v.s))
    done: dict[int, list] = {}  # lane -> [(vehicle, u[T])] of vehicles already simulated
    for veh in order:
        d_lane, direction = scene.lanes[veh.lane]
        length = veh.size[0]
        u0 = direction * veh.s
        leaders = [(w, uw) for w, uw in done.get(veh.lane, []) if uw[0] > u0]
        lead = min(leaders, key=lambda p: p[1][0]) if leaders else None
        line = None
        if scene.light is not None and scene.light.state != "green":
            s_line = scene.light.s_stop if direction > 0 else 2 * scene.cross_x - scene.light.s_stop
            u_line = direction * s_line
            gap0 = u_line - (u0 + length / 2)
            if gap0 > 0 and (scene.light.state == "red" or veh.v**2 / (2 * gap0) <= YELLOW_STOP_DECEL):
                line = u_line
        u, v = np.zeros(N_SIM), np.zeros(N_SIM)
        u[0], v[0] = u0, veh.v
        for k in range(N_SIM - 1):
            if veh.mode == "parked":
                a = 0.0
            elif veh.mode == "brake":
                a = -veh.decel
            else:
                obs = []
                if lead is not None:
                    w, uw = lead
                    vw = w.speed[k]
                    obs.append((uw[k] - w.size[0] / 2 - u[k] - length / 2, v[k] - vw, IDM_S0))
                if line is not None and u[k] + length / 2 < line:
                    obs.append((line - u[k] - length / 2, v[k], IDM_S0_LINE))
                for sp, dp, on_road in ped_sd:
                    if on_road[k] and abs(dp[k] - d_lane) < LANE_W / 2 + 1.0:
                        up = direction * sp[k]
                        if up > u[k] + length / 2 - 0.5:
                            obs.append((up - 0.3 - u[k] - length / 2, v[k], IDM_S0))
                a = idm_accel(v[k], veh.v0, obs)
            u[k + 1], v[k + 1] = _step(u[k], v[k], a)
        x, y, yaw = scene.road.offset_points(direction * u, d_lane)
        veh.traj = np.stack([x, y, yaw + (0.0 if direction > 0 else math.pi)], -1)
        veh.speed = v
        done.setdefault(veh.lane, []).append((veh, u))


def route_candidates(scene: Scene, v: float) -> list[tuple[Path, int]]:
    """Candidate ego paths in the expert's order of preference, with their lane change (+1 left, -1 right, 0)."""
    if scene.turn_radius is not None:
        r = scene.turn_radius
        s_arc = scene.light.s_stop + 1.0
        segs = [(PAST + s_arc, 0.0), (abs(r) * math.pi / 2, 1 / r), (60.0, 0.0)]
        return [(path_from_segments(segs, -PAST), 0)]
    order: list[int] = []
    if scene.lane_change is not None:
        order = [scene.lane_change]
    elif scene.try_lane_change:
        order = [1, -1]
    out = []
    for k in order:
        if scene.lane_of_offset(k * LANE_W) is None:
            continue
        length = float(np.clip(2.2 * v + 12.0, 15.0, 40.0))
        frac = np.clip(scene.road.s / length, 0.0, 1.0)
        out.append((offset_path(scene.road, k * LANE_W * (1 - np.cos(np.pi * frac)) / 2), k))
    return out + [(scene.road, 0)]


def _curve_speed_limit(path: Path, v0: float) -> np.ndarray:
    """Desired speed per path sample: v0, lowered so the expert can brake at CURVE_PLAN_B into every curve."""
    vlim = np.minimum(v0, np.sqrt(A_LAT / np.maximum(np.abs(path.kappa), 1e-6)))
    # v(s_i)^2 = min_{j >= i} vlim_j^2 + 2 b (s_j - s_i): a reversed running minimum
    reach = vlim**2 + 2 * CURVE_PLAN_B * path.s
    return np.sqrt(np.minimum.accumulate(reach[::-1])[::-1] - 2 * CURVE_PLAN_B * path.s)


def plan_along(scene: Scene, path: Path, lane_change: int) -> Plan:
    """Run IDM for the ego along `path` against everything that enters its corridor."""
    vdes = _curve_speed_limit(path, scene.ego_v0)
    obstacles_v = []  # (sigma[T], speed along path [T], relevant[T], half length)
    for veh in scene.vehicles:
        sg, lat = path.project(veh.traj[:, 0], veh.traj[:, 1])
        rel = np.abs(lat) < (veh.size[1] + EGO_WIDTH) / 2 + 0.8
        vel = np.gradient(sg, SIM_DT)
        obstacles_v.append((sg, vel, rel, veh.size[0] / 2))
    peds = []
    for p in scene.peds:
        sg, lat = path.project(p.traj[:, 0], p.traj[:, 1])
        _, d_road = scene.road.project(p.traj[:, 0], p.traj[:, 1])
        peds.append((sg, _on_road(scene, d_road) & (np.abs(lat) < 6.0)))
    line = None
    if scene.light is not None and scene.light.state != "green":
        gap0 = scene.light.s_stop - EGO_FRONT
        if gap0 > 0 and (scene.light.state == "red" or scene.ego_v**2 / (2 * gap0) <= YELLOW_STOP_DECEL):
            line = scene.light.s_stop
    sigma, v = np.zeros(N_SIM), np.zeros(N_SIM)
    v[0] = scene.ego_v
    for k in range(N_SIM - 1):
        front = sigma[k] + EGO_FRONT
        obs = []
        for sg, vel, rel, half in obstacles_v:
            if rel[k] and sg[k] > sigma[k]:
                obs.append((sg[k] - half - front, v[k] - vel[k], IDM_S0))
        if line is not None and front < line:
            obs.append((line - front, v[k], IDM_S0_LINE))
        for sg, rel in peds:
            if rel[k] and sg[k] > front - 1.0:
                obs.append((sg[k] - 0.5 - front, v[k], 3.0))
        v_des = float(np.interp(sigma[k], path.s, vdes))
        a = idm_accel(v[k], v_des, obs)
        sigma[k + 1], v[k + 1] = _step(sigma[k], v[k], a)
    return Plan(path, sigma, v, lane_change)


def agent_boxes(scene: Scene) -> np.ndarray:
    """[A, N_SIM, 4, 2] boxes of every vehicle and pedestrian over the horizon."""
    boxes = []
    for veh in scene.vehicles:
        tr = veh.traj
        boxes.append(box_corners(tr[:, 0], tr[:, 1], tr[:, 2], veh.size[0], veh.size[1]))
    for p in scene.peds:
        tr = p.traj
        boxes.append(box_corners(tr[:, 0], tr[:, 1], tr[:, 2], PED_SIZE[0], PED_SIZE[1]))
    return np.stack(boxes) if boxes else np.zeros((0, N_SIM, 4, 2))


def plan_collides(plan: Plan, boxes: np.ndarray, margin: float = SAFETY_MARGIN) -> bool:
    """Does the ego box (rotated with the path, and ST-P3's unrotated one), grown by margin, hit any agent?"""
    if len(boxes) == 0:
        return False
    x, y, yaw = plan.path.pose(plan.sigma)
    cx, cy = x + EGO_CENTER_AHEAD * np.cos(yaw), y + EGO_CENTER_AHEAD * np.sin(yaw)
    rotated = box_corners(cx, cy, yaw, EGO_LENGTH + 2 * margin, EGO_WIDTH + 2 * margin)  # [T, 4, 2]
    upright = box_corners(x + EGO_CENTER_AHEAD, y, np.zeros_like(yaw), EGO_LENGTH + 2 * margin,
                          EGO_WIDTH + 2 * margin)
    return bool(boxes_overlap(rotated[None], boxes).any() or boxes_overlap(upright[None], boxes).any())


def expert_plan(scene: Scene) -> Plan | None:
    """The first candidate plan that is collision-free (a lane change must also keep moving); None if none is."""
    boxes = agent_boxes(scene)
    for path, k in route_candidates(scene, scene.ego_v):
        plan = plan_along(scene, path, k)
        if k != 0 and plan.v[-1] < 1.0:
            continue  # a lane change that ends stopped half-way is no plan
        if not plan_collides(plan, boxes):
            return plan
    return None
