"""Scenario sampling: road layout, traffic light, other agents and the ego state, before anything moves.

A scene is built in the ego frame now. The road reference line is the centre of the ego lane; every other lane is a
constant lateral offset from it (left positive). Lanes to the left of the same-direction lanes carry oncoming
traffic. An intersection is a perpendicular cross road with one lane each way, and its light governs the main road.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .geometry import Path, path_from_segments

LANE_W = 3.5
SIDEWALK_W = 2.5
EGO_LENGTH, EGO_WIDTH = 4.084, 1.85  # ST-P3's ego box; its centre sits EGO_CENTER_AHEAD ahead of the waypoint
EGO_CENTER_AHEAD = 0.5
EGO_FRONT = EGO_CENTER_AHEAD + EGO_LENGTH / 2
PAST, AHEAD = 60.0, 140.0  # metres of road drawn behind and ahead of the ego

VEHICLE_SIZES = {  # category -> (length, width, height)
    "car": (4.5, 1.9, 1.5),
    "truck": (7.5, 2.5, 3.0),
    "bus": (11.0, 2.6, 3.2),
    "construction_vehicle": (6.0, 2.6, 2.6),
    "trailer": (8.0, 2.5, 2.8),
}
PED_SIZE = (0.6, 0.6, 1.75)

# kind -> weight. Easy kinds (free, follow, green pass) keep the history honest; the rest carry a visual cue.
KINDS = {
    "free": 0.12, "follow": 0.10, "lead_brake": 0.12, "light": 0.20, "light_start": 0.06, "pedestrian": 0.12,
    "blocked": 0.12, "curve": 0.10, "turn": 0.08, "lane_change_cmd": 0.03,
}


@dataclass
class Vehicle:
    id: str
    category: str
    lane: int  # index into Scene.lanes
    s: float  # arc length of the box centre along the road reference, now
    v: float  # m/s along the lane's direction of travel
    v0: float  # desired speed
    mode: str = "idm"  # idm | brake (constant decel until stopped) | parked (never moves)
    decel: float = 0.0
    traj: np.ndarray | None = None  # [T, 3] x, y, yaw at SIM_DT steps, filled by the simulation
    speed: np.ndarray | None = None  # [T]

    @property
    def size(self) -> tuple[float, float, float]:
        return VEHICLE_SIZES[self.category]


@dataclass
class Pedestrian:
    id: str
    x: float
    y: float
    heading: float
    speed: float
    traj: np.ndarray | None = None  # [T, 3]


@dataclass
class Light:
    s_stop: float  # stop line of the main road (ego direction), along the road reference
    state: str  # red | yellow | green


@dataclass
class Scene:
    kind: str
    road: Path  # centre of the ego lane
    lanes: list[tuple[float, int]]  # (lateral offset of the lane centre, direction +1 with ego / -1 oncoming)
    ego_lane: int
    edges: tuple[float, float]  # (right, left) lateral offsets of the carriageway edges
    ego_v: float
    ego_a: float
    ego_v0: float
    command: str = "FORWARD"
    light: Light | None = None
    cross_x: float | None = None  # along-road position of the cross road's centre line
    turn_radius: float | None = None  # route turns at the stop line + 1 m with this radius (sign: left +)
    lane_change: int | None = None  # preferred lane change (+1 left / -1 right) from the command
    try_lane_change: bool = False  # blocked lane: look for a free neighbour lane
    vehicles: list[Vehicle] = field(default_factory=list)
    peds: list[Pedestrian] = field(default_factory=list)

    def same_dir_lanes(self) -> list[int]:
        return [i for i, (_, d) in enumerate(self.lanes) if d > 0]

    def lane_of_offset(self, d: float, direction: int = 1) -> int | None:
        for i, (off, dd) in enumerate(self.lanes):
            if dd == direction and abs(off - d) < 1e-6:
                return i
        return None


def _u(rng: np.random.Generator, lo: float, hi: float) -> float:
    return float(rng.uniform(lo, hi))


def _layout(rng: np.random.Generator, n_same: int, ego_lane: int, n_opp: int) -> tuple[list, tuple[float, float]]:
    lanes = [((j - ego_lane) * LANE_W, 1) for j in range(n_same)]
    left_same = (n_same - 1 - ego_lane) * LANE_W + LANE_W / 2
    lanes += [(left_same + LANE_W / 2 + k * LANE_W, -1) for k in range(n_opp)]
    return lanes, (-ego_lane * LANE_W - LANE_W / 2, left_same + n_opp * LANE_W)


def _free_slot(scene: Scene, lane: int, s: float, length: float, gap: float = 6.0) -> bool:
    for v in scene.vehicles:
        if v.lane == lane and abs(v.s - s) < (v.size[0] + length) / 2 + gap:
            return False
    return True


def _add_vehicle(scene, rng, lane, s, v, v0, category=None, mode="idm", decel=0.0) -> Vehicle | None:
    if category is None:
        category = str(rng.choice(["car", "car", "car", "car", "truck", "bus"]))
    if not _free_slot(scene, lane, s, VEHICLE_SIZES[category][0]):
        return None
    veh = Vehicle(f"veh{len(scene.vehicles)}", category, lane, s, v, v0, mode, decel)
    scene.vehicles.append(veh)
    return veh


def _add_distractors(scene: Scene, rng: np.random.Generator) -> None:
    """Traffic in the other lanes and people on the pavement: things the expert must see but not react to."""
    for lane, (_, direction) in enumerate(scene.lanes):
        if lane == scene.ego_lane:
            continue
        for _ in range(int(rng.integers(0, 3))):
            v = max(0.0, scene.ego_v0 + _u(rng, -2, 2)) if direction > 0 else _u(rng, 6, 13)
            s = _u(rng, -25, 75) if direction > 0 else _u(rng, 10, 90)
            if scene.cross_x is not None and direction < 0 and s > scene.cross_x - 15:
                continue  # oncoming cars beyond the junction would cross the ego's turn: keep the junction clear
            _add_vehicle(scene, rng, lane, s, v, v)
    right, left = scene.edges
    for _ in range(int(rng.integers(0, 3))):
        side = right - 1.2 if rng.random() < 0.6 else left + 1.2
        s = _u(rng, 6, 45)
        walking = rng.random() < 0.6
        heading = (0.0 if rng.random() < 0.5 else math.pi) if walking else _u(rng, -math.pi, math.pi)
        x, y, yaw = scene.road.offset_points(np.array(s), side)
        scene.peds.append(Pedestrian(f"ped{len(scene.peds)}", float(x), float(y), float(yaw) + heading,
                                     _u(rng, 1.0, 1.5) if walking else 0.0))


def _stopping_distance(v: float, decel: float = 3.5) -> float:
    return v * v / (2 * decel)


def sample_scene(rng: np.random.Generator, kind: str | None = None) -> Scene:
    kinds = list(KINDS)
    if kind is None:
        p = np.array([KINDS[k] for k in kinds])
        kind = kinds[int(rng.choice(len(kinds), p=p / p.sum()))]
    n_same = int(rng.choice([1, 2, 3], p=[0.2, 0.5, 0.3]))
    if kind in ("blocked", "lane_change_cmd"):
        n_same = max(n_same, 2)
    ego_lane = int(rng.integers(0, n_same))
    n_opp = int(rng.choice([0, 1, 2], p=[0.3, 0.4, 0.3]))
    v0 = _u(rng, 6.0, 14.0)
    segments: list[tuple[float, float]] = [(PAST + AHEAD, 0.0)]
    command, turn_radius, light, cross_x, lane_change = "FORWARD", None, None, None, None
    ego_v, ego_a = v0, float(np.clip(rng.normal(0, 0.15), -0.4, 0.4))

    if kind == "curve":
        s_c = _u(rng, -25, 35)
        kappa = (1 if rng.random() < 0.5 else -1) / _u(rng, 35, 140)
        segments = [(PAST + s_c, 0.0), (AHEAD - s_c, kappa)] if s_c > -PAST else [(PAST + AHEAD, kappa)]
    if kind == "turn":
        command = "LEFT" if rng.random() < 0.5 else "RIGHT"
        ego_lane = n_same - 1 if command == "LEFT" else 0
        ego_v = _u(rng, 4.0, 7.0)  # slow and close, so the turn is under way within the 3 s horizon
        v0 = max(ego_v, 7.0)
    if kind == "light_start":
        ego_v, ego_a = 0.0, 0.0
    road = path_from_segments(segments, -PAST)
    lanes, edges = _layout(rng, n_same, ego_lane, n_opp)

    if kind in ("light", "light_start", "turn"):
        r0 = _u(rng, 7.0, 9.0)
        if kind == "light":
            state = str(rng.choice(["red", "yellow", "green"], p=[0.45, 0.2, 0.35]))
            s_stop = EGO_FRONT + _u(rng, max(10.0, _stopping_distance(ego_v) + 5), 60.0)
        elif kind == "light_start":
            state = "green" if rng.random() < 0.65 else "red"
            s_stop = EGO_FRONT + _u(rng, 1.0, 3.0)
            v0 = _u(rng, 8.0, 13.0)
        else:
            state = "green" if rng.random() < 0.75 else "red"
            v_turn = math.sqrt(3.0 * r0)
            brake = max(0.0, ego_v**2 - v_turn**2) / (2 * 2.0)
            lo = _stopping_distance(ego_v) + 1.5 if state == "red" else max(0.5, brake + 0.5)
            s_stop = EGO_FRONT + _u(rng, lo, lo + 3.0)
        light = Light(s_stop, state)
        cross_x = s_stop + 1.0 + r0 + LANE_W / 2
        if kind == "turn":
            turn_radius = r0 if command == "RIGHT" else r0 + LANE_W
            turn_radius *= -1 if command == "RIGHT" else 1
    if kind == "lane_change_cmd":
        options = [k for k in (1, -1) if 0 <= ego_lane + k < n_same]
        lane_change = int(rng.choice(options))
        command = "LEFT" if lane_change > 0 else "RIGHT"

    scene = Scene(kind, road, lanes, ego_lane, edges, ego_v, ego_a, v0, command, light, cross_x, turn_radius,
                  lane_change, try_lane_change=(kind == "blocked"))
    ego = scene.ego_lane
    if kind == "follow" or (kind == "curve" and rng.random() < 0.4):
        gap = 2.5 + ego_v * _u(rng, 1.2, 2.5)
        _add_vehicle(scene, rng, ego, EGO_FRONT + gap + 2.3, ego_v, ego_v)
        scene.ego_v0 = ego_v + _u(rng, 0.0, 2.0)
    elif kind == "lead_brake":
        gap = 3.0 + ego_v * _u(rng, 1.3, 2.5)
        cat = str(rng.choice(["car", "car", "truck", "bus"]))
        _add_vehicle(scene, rng, ego, EGO_FRONT + gap + VEHICLE_SIZES[cat][0] / 2, ego_v, ego_v, cat,
                     "brake", _u(rng, 2.5, 5.0))
    elif kind == "light" and state != "green" and rng.random() < 0.35:
        for k in range(int(rng.integers(1, 3))):  # a queue already waiting at the red
            _add_vehicle(scene, rng, ego, s_stop - 3.0 - k * 7.0, 0.0, 0.0, "car")
    elif kind == "pedestrian":
        s_p = _u(rng, max(12.0, _stopping_distance(ego_v) + 9.0), 45.0)
        right, left = edges
        d0 = _u(rng, right + 0.3, left - 0.3)
        to_left = d0 < 0 if abs(d0) > 0.5 else rng.random() < 0.5  # walking into, or across, the ego lane
        x, y, yaw = road.offset_points(np.array(s_p), d0)
        scene.peds.append(Pedestrian("ped_x", float(x), float(y), float(yaw) + (1 if to_left else -1) * math.pi / 2,
                                     _u(rng, 0.9, 1.6)))
    elif kind == "blocked":
        cat = str(rng.choice(["construction_vehicle", "trailer"]))
        s_o = EGO_FRONT + _u(rng, max(14.0, _stopping_distance(ego_v) + 6), 55.0)
        _add_vehicle(scene, rng, ego, s_o, 0.0, 0.0, cat, "parked")
        if rng.random() < 0.3:  # sometimes the neighbour lane is busy too, so the expert has to stop
            for k in (1, -1):
                lane = scene.lane_of_offset(k * LANE_W)
                if lane is not None:
                    _add_vehicle(scene, rng, lane, _u(rng, -2, 20), ego_v, ego_v)
    elif kind == "light_start" and state == "green" and rng.random() < 0.3:
        _add_vehicle(scene, rng, ego, s_stop + _u(rng, 6, 15), _u(rng, 2, 5), v0)  # a car already pulling away

    _add_distractors(scene, rng)
    if rng.random() < 0.15 and kind not in ("blocked", "lane_change_cmd"):
        # a parked works vehicle in another lane: it looks like a blocked lane, but not the ego's
        others = [i for i in scene.same_dir_lanes() if i != ego]
        if others:
            _add_vehicle(scene, rng, int(rng.choice(others)), _u(rng, 15, 50), 0.0, 0.0, "construction_vehicle", "parked")
    return scene
