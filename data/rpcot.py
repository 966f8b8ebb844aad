"""RP-CoT drafted by rules from a real sample's own annotations: `drive-r1 data rp-cot`.

The paper's stage-2 data (4,072 samples) was drafted by an LLM from the DriveLM, nuScenes-QA and nuScenes-MQA
annotations of nuScenes scenes and then checked by people. The synthetic world writes its CoTs from its generator's
facts (`data.cot`); a sample converted from nuScenes or DriveLM (`drive-r1 data nuscenes`, `data drivelm`) has no
such facts and no `cot`, so stage-2 SFT and fast-and-slow could not run on it. This module drafts both CoTs from
what every converted sample carries, in the same structure as the synthetic world's, so that everything that reads a
CoT reads these too:

- the annotated agents (boxes now and over the next 3 s, in the ego frame), projected onto the ego's GT path;
- the ego status and the mission command;
- the meta-action of the GT future (`data.meta_action`), which the decision line states.

Both CoTs open with a fact line (`Pedestrian: ... Lead: ...`, read by `data.cot.parse_fact_line`);
the long one then walks the paper's five domains under `data.cot.LONG_LABELS`, the short one has the last,
`Ego decision:`. The decision sentence is "<cue>, so I <action>." with one phrasing per cue family in
`data.cot.CUE_TEMPLATES`, so `data.cot.parse_decision` (the eval's "cue named" column, the cue reward) reads it,
and both end with the `Meta-action:` line that the meta-action reward parses.

What it does not know, it does not say. nuScenes annotates no traffic lights, lane lines or signs (the map expansion
is not read), so no clause names a light or a lane count, and a stop or a slowdown with nothing annotated in the
path is written as "the way ahead is not yet open", not as a red light. The paper's drafts drew on DriveLM's free-text answers too; these do not
(a sample's `qa` is left as it is, for stage-1). This is a rule-based stand-in for the LLM draft, with no human check.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .cot import CUE_TEMPLATES, LONG_LABELS, distance_bracket
from .schema import (
    DT,
    HUMAN_CATEGORIES,
    VEHICLE_CATEGORIES,
    DataError,
    PlanningSample,
    atomic_write_text,
    read_samples,
    relocate,
    same_file,
    write_jsonl,
)
from .text import format_decision

EGO_HALF_WIDTH, EGO_HALF_LENGTH = 1.85 / 2, 4.084 / 2  # m; the ST-P3 ego box (rewards/raster.py)
PATH_MARGIN = 0.5  # m of clearance beyond both half-widths: an agent closer to the path than this is in it
LOOKAHEAD = 50.0  # m along the path: the farthest distance bracket the fact line names
PED_NEAR = 1.0  # m beyond the in-path width: a pedestrian this close to the path is named, on its side
COUNT_RADIUS = 30.0  # m: the element-recognition sentence counts agents within this distance
STOPPED_SPEED = 0.5  # m/s: an agent or ego slower than this is stopped
BRAKING_DECEL = 1.0  # m/s^2: an agent whose mean speed over its second annotated second is this much below that
# over its first is braking (speeds over whole seconds, since nuScenes boxes jitter by about 0.1 m)
LEAD_FOLLOW_GAP = 40.0  # m: a moving lead vehicle closer than this is what the ego follows
BEND_MIN_DEG = 10.0  # a path whose heading turns by this much bends: its "lane change" (GPT-Driver's lateral rule
# for an offset of 2 to 4 m) is a gentle bend of the road, not a change of lane

KNOWLEDGE = {
    "pedestrian": "Pedestrians on the road have priority.",
    "pedestrian_clear": "Yield to people near the road; one clear of my path needs no braking.",
    "blocked": "Stop behind a stopped vehicle in the path with a safe gap.",
    "lead_brake": "When the vehicle ahead brakes, slow down to keep a safe gap.",
    "lead_follow": "Keep a safe time gap to the vehicle ahead.",
    "route_turn": "Turns call for a low speed and a check of the crossing traffic.",
    "curve": "In a bend, follow the lane and keep speed safe.",
    "lane_free": "A lane change needs a clear gap in the next lane.",
    "waiting": "Adjust the speed to what the way ahead allows.",
    "free": "On a clear road, hold the lane and a steady speed.",
}


def path_polyline(sample: PlanningSample) -> np.ndarray:
    """[K, 2] the ego's GT path from the origin through the valid future points, then straight on along its last
    heading to LOOKAHEAD m past its end (a standing ego's path runs straight ahead along x)."""
    pts = [np.zeros(2)]
    for p, m in zip(sample.future, sample.future_mask):
        if not m:
            break
        pts.append(np.asarray(p, dtype=np.float64))
    heading = np.array([1.0, 0.0])
    for a, b in zip(pts[-2::-1], pts[:0:-1]):  # the last segment at least 0.1 m long
        if np.linalg.norm(b - a) >= 0.1:
            heading = (b - a) / np.linalg.norm(b - a)
            break
    pts.append(pts[-1] + LOOKAHEAD * heading)
    line = np.stack(pts)
    keep = np.r_[True, np.linalg.norm(np.diff(line, axis=0), axis=1) > 1e-6]  # drop repeated points
    return line[keep]


def path_coords(line: np.ndarray, xy: Sequence[float]) -> tuple[float, float]:
    """(s, d): arc length along the polyline `line` [K, 2] to the point nearest `xy`, and the signed distance from
    it (left positive). Behind the first point s is negative (the first segment's line, extended)."""
    p = np.asarray(xy[:2], dtype=np.float64)
    a, b = line[:-1], line[1:]  # [K-1, 2]
    seg = b - a
    length = np.linalg.norm(seg, axis=1)  # [K-1]
    t_line = np.einsum("kj,kj->k", p - a, seg) / length**2  # [K-1] position along each segment's line
    t = np.clip(t_line, 0.0, 1.0)
    t[0] = min(t_line[0], 1.0)  # the first segment runs on backwards
    near = a + t[:, None] * seg
    k = int(np.argmin(np.linalg.norm(p - near, axis=1)))
    s = float(np.r_[0.0, np.cumsum(length)][k] + t[k] * length[k])
    cross = seg[k, 0] * (p[1] - a[k, 1]) - seg[k, 1] * (p[0] - a[k, 0])
    return s, float(cross / length[k])


def agent_motion(pose: Sequence[float], future: Sequence[Sequence[float] | None]) -> tuple[float | None, float | None]:
    """(speed m/s, acceleration m/s^2) of an annotated agent: the speed over its first annotated step, the
    acceleration from the mean speeds of its first and second annotated second. None where the boxes are missing."""
    track = [pose] + list(future)

    def mean_speed(i: int, j: int) -> float | None:
        if j >= len(track) or track[i] is None or track[j] is None:
            return None
        return math.dist(track[i][:2], track[j][:2]) / ((j - i) * DT)

    speed = mean_speed(0, 1)
    v1, v2 = mean_speed(0, 2), mean_speed(2, 4)
    return speed, (None if v1 is None or v2 is None else (v2 - v1) / (2 * DT))


def annotation_facts(sample: PlanningSample) -> dict[str, Any]:
    """What the sample's annotations say about the scene, in the form the drafts are written from.

    lead: the nearest vehicle whose box overlaps the ego's path corridor (EGO_HALF_WIDTH + its half-width +
    PATH_MARGIN) within LOOKAHEAD m ahead: {distance (m, from the ego's front to its rear), category, speed,
    braking, stopped}. pedestrian: the nearest pedestrian within PED_NEAR m of that corridor and LOOKAHEAD m ahead:
    {distance, side: "in my path" | "on the left" | "on the right"}. counts: agents within COUNT_RADIUS m by category.
    """
    line = path_polyline(sample)
    lead = ped = None
    counts: Counter[str] = Counter()
    for ag in sample.agents:
        if math.hypot(ag.pose[0], ag.pose[1]) <= COUNT_RADIUS:
            counts[ag.category] += 1
        s, d = path_coords(line, ag.pose)
        length, width = ag.size
        if ag.category in VEHICLE_CATEGORIES:
            gap = s - length / 2 - EGO_HALF_LENGTH
            if gap <= 0 or gap > LOOKAHEAD or abs(d) > EGO_HALF_WIDTH + width / 2 + PATH_MARGIN:
                continue
            if lead is None or gap < lead["distance"]:
                speed, accel = agent_motion(ag.pose, ag.future)
                stopped = speed is not None and speed < STOPPED_SPEED
                braking = not stopped and accel is not None and accel < -BRAKING_DECEL
                lead = {"distance": round(gap, 1), "category": ag.category.replace("_", " "),
                        "speed": None if speed is None else round(speed, 2),
                        "accel": None if accel is None else round(accel, 2), "braking": braking, "stopped": stopped}
        elif ag.category in HUMAN_CATEGORIES:
            inside = EGO_HALF_WIDTH + PATH_MARGIN
            gap = s - EGO_HALF_LENGTH
            if gap <= 0 or gap > LOOKAHEAD or abs(d) > inside + PED_NEAR:
                continue
            if ped is None or gap < ped["distance"]:
                side = "in my path" if abs(d) <= inside else ("on the left" if d > 0 else "on the right")
                speed, _ = agent_motion(ag.pose, ag.future)
                ped = {"distance": round(gap, 1), "side": side, "speed": None if speed is None else round(speed, 2)}
    meta = sample.meta_action
    end = line[-1] - line[-2]  # the path's heading at its end (the straight extension)
    turn = math.degrees(math.atan2(end[1], end[0]))
    bend = "straight" if abs(turn) < BEND_MIN_DEG else ("left" if turn > 0 else "right")
    f: dict[str, Any] = {"lead": lead, "pedestrian": ped, "counts": dict(sorted(counts.items())),
                         "command": sample.command, "meta_action": meta, "bend": bend,
                         "speed": float(sample.ego_status["speed"])}
    f["cue"] = primary_cue(f)
    return f


def primary_cue(f: dict[str, Any]) -> str:
    """The one annotated element the GT decision is read as hinging on, in order: a pedestrian the ego slows or
    waits for (or passes), a stopped or braking lead vehicle, a turn or lane change of the path, a lead vehicle it
    follows, slowing or a wait with nothing annotated ahead, else a free road. A GT "lane change" whose path
    turns by BEND_MIN_DEG or more is read as a bend ("curve")."""
    lon, lat = f["meta_action"]["longitudinal"], f["meta_action"]["lateral"]
    slowing = lon in ("decelerate", "stop")
    ped, lead = f["pedestrian"], f["lead"]
    if ped is not None and (ped["side"] == "in my path" or ped["distance"] < 15):
        return "pedestrian" if slowing else "pedestrian_clear"
    if lead is not None and lead["stopped"] and lead["distance"] < 30:
        return "blocked"
    if lead is not None and lead["braking"] and slowing:
        return "lead_brake"
    if lat.endswith("turn"):
        return "route_turn"
    if lat.endswith("lane change"):
        return "lane_free" if f["bend"] == "straight" else "curve"
    if lead is not None and lead["distance"] < LEAD_FOLLOW_GAP:
        return "lead_follow"
    if slowing:  # nothing annotated explains it: a light, a sign or a queue beyond the boxes
        return "waiting"
    return "free"


def cue_sentence(f: dict[str, Any]) -> str:
    """The decisive annotated fact in its family's first phrasing, capitalised."""
    cue, lat = f["cue"], f["meta_action"]["lateral"]
    slots: dict[str, str] = {}
    if cue in ("pedestrian", "pedestrian_clear"):
        side = f["pedestrian"]["side"]
        if cue == "pedestrian_clear" and side == "in my path":
            cue = "pedestrian_leaving"
        slots["side"] = "ahead" if side == "in my path" else side
    elif cue in ("blocked", "lead_brake", "lead_follow"):
        slots["category"] = f["lead"]["category"]
    elif cue in ("route_turn", "lane_free"):
        slots["direction"] = lat.split()[0]
    elif cue == "curve":
        slots["bend"] = f["bend"]
    text = CUE_TEMPLATES[cue][0].format(**slots)
    return text[0].upper() + text[1:]


def decision_phrase(f: dict[str, Any]) -> str:
    lon, lat = f["meta_action"]["longitudinal"], f["meta_action"]["lateral"]
    act = {"accelerate": "speed up", "keep speed": "keep speed", "decelerate": "slow down",
           "stop": "stay stopped"}[lon]
    if lon == "decelerate" and f["cue"] in ("pedestrian", "blocked"):
        act = "slow to a stop"
    if lat == "straight":
        return f"{act} and hold my lane"
    if lat.endswith("lane change"):
        return f"{act} and follow the bend" if f["cue"] == "curve" else f"{act} and change to the {lat.split()[0]} lane"
    return f"{act} and turn {lat.split()[0]}"


def fact_line(f: dict[str, Any]) -> str:
    """"Pedestrian: ... Lead: ..." in `data.cot.fact_line`'s form, for the facts nuScenes annotates (no light, and no
    lane: a stopped vehicle in the path is the lead, "stopped")."""
    ped, lead = f["pedestrian"], f["lead"]
    parts = [f"Pedestrian: {distance_bracket(ped['distance'])} ahead {ped['side']}." if ped else "Pedestrian: none."]
    if lead is None:
        parts.append("Lead: none.")
    else:
        state = ", stopped" if lead["stopped"] else (", braking" if lead["braking"] else "")
        parts.append(f"Lead: {distance_bracket(lead['distance'])} ahead{state}.")
    return " ".join(parts)


def _plural(n: int, noun: str) -> str:
    if n == 1:
        return f"1 {noun}"
    return f"{n} {noun}es" if noun.endswith("us") else f"{n} {noun}s"


def _elements(f: dict[str, Any]) -> str:
    items = [_plural(n, cat.replace("_", " ")) for cat, n in sorted(f["counts"].items(), key=lambda kv: -kv[1])]
    if not items:
        return f"No road users within {COUNT_RADIUS:.0f} m."
    return f"Within {COUNT_RADIUS:.0f} m: " + ", ".join(items[:4]) + "."


def _graph(f: dict[str, Any]) -> str:
    goal = {"LEFT": "turn left", "RIGHT": "turn right", "FORWARD": "go forward"}[f["command"]]
    lat = f["meta_action"]["lateral"]
    if lat.endswith("turn"):
        path = f"turns {lat.split()[0]}"
    elif lat.endswith("lane change"):
        path = f"moves one lane {lat.split()[0]}" if f["bend"] == "straight" else f"bends {f['bend']}"
    else:
        path = "runs straight" if f["bend"] == "straight" else f"bends {f['bend']}"
    return f"The mission goal is to {goal}; my path {path}."


def _targets(f: dict[str, Any]) -> str:
    """How the lead vehicle and the pedestrian move (the fact line already says where they are)."""
    parts = []
    lead, ped = f["lead"], f["pedestrian"]
    if lead is not None:
        if lead["stopped"]:
            parts.append(f"the {lead['category']} in my path is stopped")
        elif lead["braking"]:
            parts.append(f"the {lead['category']} in my path slows by {-lead['accel']:.1f} m/s^2")
        elif lead["speed"] is not None:
            parts.append(f"the {lead['category']} in my path moves at {lead['speed']:.1f} m/s, me at "
                         f"{f['speed']:.1f} m/s")
    if ped is not None and ped["speed"] is not None:
        parts.append("the pedestrian stands still" if ped["speed"] < STOPPED_SPEED
                     else f"the pedestrian walks at {ped['speed']:.1f} m/s")
    if not parts:
        return "No target needs a reaction."
    s = "; ".join(parts)
    return s[0].upper() + s[1:] + "."


def draft(sample: PlanningSample) -> tuple[dict[str, str], dict[str, Any]]:
    """({short, long}, the facts they were written from) for one sample."""
    f = annotation_facts(sample)
    decide = f"{cue_sentence(f)}, so I {decision_phrase(f)}."
    body = [KNOWLEDGE[f["cue"]], _elements(f), _graph(f), _targets(f), decide]
    domains = " ".join(f"{label} {text}" for label, text in zip(LONG_LABELS, body))
    meta = format_decision(f["meta_action"])
    return {"short": f"{fact_line(f)} {LONG_LABELS[-1]} {decide} {meta}",
            "long": f"{fact_line(f)} {domains} {meta}"}, f


def meta_path(out: Path) -> Path:
    """The side file of `--out`: its last suffix replaced by .meta.json (train.jsonl -> train.meta.json)."""
    return out.with_suffix(".meta.json")


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(
        prog="drive-r1 data rp-cot",
        description="Draft the short and long RP-CoT of every sample from its own annotations (agents, ego status, "
                    "command, GT meta-action), for nuScenes or DriveLM samples that have none. Writes the samples "
                    "with `cot` filled to OUT, and the counts per decisive cue to OUT with its last suffix replaced "
                    "by .meta.json (--out cot/train.jsonl writes cot/train.meta.json).")
    ap.add_argument("--data", required=True, help="planning-sample JSONL (drive-r1 data nuscenes / drivelm)")
    ap.add_argument("--out", required=True, help="output JSONL (image paths are rewritten relative to it)")
    ap.add_argument("--keep-existing", action="store_true",
                    help="leave a sample that already has both CoTs as it is (default: every sample is redrafted)")
    args = ap.parse_args(argv)
    src, out = Path(args.data), Path(args.out)
    side = meta_path(out)
    if same_file(out, src):
        raise DataError(f"{out}: --out must differ from --data (the input is never overwritten)")
    if same_file(side, src):
        raise DataError(f"{side}: the side file of --out {out} would overwrite --data (the input is never "
                        "overwritten); choose another --out")
    samples = read_samples(src)  # raises on a file with no samples
    cues: Counter[str] = Counter()
    kept = 0
    for s in samples:
        if args.keep_existing and {"short", "long"} <= s.cot.keys():
            kept += 1
            continue
        s.cot, f = draft(s)
        s.cot_mode = None
        cues[f["cue"]] += 1
    out.parent.mkdir(parents=True, exist_ok=True)
    write_jsonl(out, [relocate(s, out.parent) for s in samples])  # image paths relative to the new file
    meta = {"source": str(src), "samples": len(samples), "drafted": len(samples) - kept, "kept": kept,
            "cues": dict(cues.most_common())}
    atomic_write_text(side, json.dumps(meta, indent=2) + "\n")
    print(f"drafted the RP-CoT of {meta['drafted']} of {len(samples)} samples into {out}; decisive cues: "
          + ", ".join(f"{k} {v}" for k, v in cues.most_common()))
    return 0


__all__ = ["annotation_facts", "draft", "path_polyline", "path_coords", "agent_motion", "primary_cue", "main"]
