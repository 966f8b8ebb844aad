"""One synthetic sample: sample a scene, move the agents, plan the expert, and read off history, facts and labels."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..meta_action import derive_command, derive_meta_action
from ..schema import DT, N_FUTURE, N_HISTORY, Agent, PlanningSample
from .scenario import EGO_FRONT, LANE_W, Scene, sample_scene
from .sim import EVERY, Plan, expert_plan, simulate_agents

MAX_TRIES = 40  # scenes whose expert finds no safe plan are re-drawn; in practice < 2% are


@dataclass
class WorldSample:
    sample: PlanningSample  # images, qa and cot are filled in by the caller
    scene: Scene
    plan: Plan
    facts: dict[str, Any]
    brake_lights: list[bool]  # per vehicle in scene.vehicles


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def ego_history(scene: Scene) -> list[list[float]]:
    """Past positions at -2.0 ... -0.5 s along the ego lane, under constant acceleration ego_a (never reversing)."""
    v, a = scene.ego_v, scene.ego_a
    out = []
    for k in range(N_HISTORY, 0, -1):
        t = -k * DT
        if a > 0 and v + a * t < 0:
            t = -v / a  # standing still before it set off
        s = v * t + 0.5 * a * t * t
        x, y, _ = scene.road.pose(s)
        out.append([round(float(x), 2), round(float(y), 2)])
    return out


def _is_braking(speed: np.ndarray, parked: bool) -> bool:
    """Brake lights: decelerating by more than 1 m/s^2 over the first second, or held at a standstill."""
    if parked:
        return False
    return bool((speed[2 * EVERY] - speed[0]) / (2 * EVERY * 0.1) < -1.0 or speed[0] < 0.1)


def scene_facts(scene: Scene, plan: Plan, brake: list[bool], meta_action: dict[str, str]) -> dict[str, Any]:
    """What the images show and what the expert decided; CoT and QA are written from these alone."""
    f: dict[str, Any] = {"kind": scene.kind, "speed": round(scene.ego_v, 2), "command": scene.command,
                         "meta_action": meta_action}
    f["lanes"] = {"count": len(scene.same_dir_lanes()), "ego_from_right": scene.ego_lane + 1,
                  "oncoming": sum(1 for _, d in scene.lanes if d < 0)}
    light = None
    if scene.light is not None:
        gap = scene.light.s_stop - EGO_FRONT
        stops = scene.light.state == "red" or (
            scene.light.state == "yellow" and gap > 0 and scene.ego_v**2 / (2 * gap) <= 4.0)
        light = {"state": scene.light.state, "distance": round(max(gap, 0.0), 1), "stops": bool(stops)}
    f["light"] = light
    f["intersection"] = None if scene.cross_x is None else {"distance": round(scene.cross_x - LANE_W - EGO_FRONT, 1)}
    lead = blocked = None
    for veh, br in zip(scene.vehicles, brake):
        if veh.lane != scene.ego_lane or veh.s <= 0:
            continue
        gap = veh.s - veh.size[0] / 2 - EGO_FRONT
        if gap > 60:
            continue
        if veh.mode == "parked":
            if blocked is None or gap < blocked["distance"]:
                blocked = {"distance": round(gap, 1), "category": veh.category}
        elif lead is None or gap < lead["distance"]:
            lead = {"distance": round(gap, 1), "category": veh.category, "braking": br,
                    "stopped": bool(veh.speed[0] < 0.1)}
    f["lead"], f["blocked"] = lead, blocked
    ped = None
    right, left = scene.edges
    for p in scene.peds:
        s, d = scene.road.project(p.traj[:1, 0], p.traj[:1, 1])
        s, d = float(s[0]), float(d[0])
        if right < d < left and s > EGO_FRONT - 1:
            side = "in the ego lane" if abs(d) < LANE_W / 2 else ("on the left" if d > 0 else "on the right")
            if ped is None or s < ped["distance"]:
                ped = {"distance": round(s - EGO_FRONT, 1), "side": side}
    f["pedestrian"] = ped
    f["pavement_pedestrians"] = len(scene.peds) - (1 if ped else 0)
    kap = scene.road.curvature(np.linspace(0, 50, 26))
    k_max = kap[np.argmax(np.abs(kap))]
    f["bend"] = "straight" if abs(k_max) < 1 / 300 else ("left" if k_max > 0 else "right")
    f["lane_change"] = plan.lane_change
    f["cue"] = primary_cue(scene, plan, f)
    return f


def primary_cue(scene: Scene, plan: Plan, f: dict[str, Any]) -> str:
    """The one visual element the expert's decision hinges on (names the cue statistics in meta.json)."""
    light = f["light"]
    if scene.kind == "turn":
        return "red_light" if light["stops"] else "turn"
    if scene.kind == "light":
        if light["state"] == "yellow":
            return "yellow_stop" if light["stops"] else "yellow_go"
        return "red_light" if light["state"] == "red" else "green_light"
    if scene.kind == "light_start":
        return "green_start" if light["state"] == "green" else "red_wait"
    if scene.kind == "blocked":
        return "blocked_change" if plan.lane_change else "blocked_stop"
    if scene.kind == "pedestrian" and f["meta_action"]["longitudinal"] in ("keep speed", "accelerate"):
        return "pedestrian_clear"  # on the road, but walking clear of the ego's path within the horizon
    if scene.kind == "lane_change_cmd":
        return "command_change" if plan.lane_change else "free"
    return {"follow": "lead_follow"}.get(scene.kind, scene.kind)


def generate(rng: np.random.Generator, sample_id: str, kind: str | None = None) -> WorldSample:
    """Draw scenes until the expert finds a safe plan, then build the sample (without images, qa or cot)."""
    for _ in range(MAX_TRIES):
        scene = sample_scene(rng, kind)
        simulate_agents(scene)
        plan = expert_plan(scene)
        if plan is not None:
            break
    else:
        raise RuntimeError(f"{sample_id}: no safe expert plan in {MAX_TRIES} scenes (kind {kind})")
    poses = plan.poses()[EVERY::EVERY]  # [6, 3] at 0.5 ... 3.0 s
    future = [[round(float(x), 2), round(float(y), 2)] for x, y, _ in poses]
    assert len(future) == N_FUTURE
    brake = [_is_braking(v.speed, v.mode == "parked") for v in scene.vehicles]
    agents = []
    for veh in scene.vehicles:
        agents.append(_agent(veh.id, veh.category, veh.size[:2], veh.traj))
    for p in scene.peds:
        agents.append(_agent(p.id, "pedestrian", (0.6, 0.6), p.traj))
    command = scene.command
    k0 = float(scene.road.curvature(0.0))
    sample = PlanningSample(
        id=sample_id, scene=sample_id, images=[], ego_history=ego_history(scene),
        ego_status={"speed": round(scene.ego_v, 3), "accel": round(scene.ego_a, 3),
                    "yaw_rate": round(scene.ego_v * k0, 4)},
        command=command, future=future, future_mask=[1] * N_FUTURE,
        meta_action=derive_meta_action(future), agents=agents,
    )
    facts = scene_facts(scene, plan, brake, sample.meta_action)
    facts["stp3_command"] = derive_command(future)
    return WorldSample(sample, scene, plan, facts, brake)


def _agent(aid: str, category: str, size, traj: np.ndarray) -> Agent:
    def pose(row) -> list[float]:
        return [round(float(row[0]), 2), round(float(row[1]), 2), round(_wrap(float(row[2])), 3)]

    return Agent(id=aid, category=category, size=[round(float(size[0]), 2), round(float(size[1]), 2)],
                 pose=pose(traj[0]), future=[pose(traj[k]) for k in range(EVERY, len(traj), EVERY)])
