"""nuScenes -> planning samples, read straight from the JSON tables (no nuscenes-devkit: it pins numpy<2).

    drive-r1 data nuscenes --dataroot D --version v1.0-mini|v1.0-trainval --split train|val --out DIR
                           [--all-cameras] [--scenes FILE] [--skip-image-check]

writes DIR/{split}.jsonl (one `data.schema.PlanningSample` per keyframe) and DIR/{split}.meta.json (counts).

Choices, each one a place where converters in the wild differ:
- Frame: the ego pose of the keyframe's LIDAR_TOP sample_data (CAM_FRONT when a sample has no lidar), x forward,
  y left. Global points go through the full inverse rotation R^T (p - t); quaternions are [w, x, y, z].
- Steps are keyframes (2 Hz): history = keyframes i-4 .. i-1 (oldest first), future = i+1 .. i+6, as ST-P3 and
  UniAD count them, whatever the exact microsecond gaps.
- Scene end: missing future points are [0, 0] with future_mask 0. Scene start: missing history points repeat
  the earliest available past point; with no past keyframe at all they are [0, 0] (the current position). No
  keyframe is ever dropped.
- Ego status: from `can_bus/{scene}_pose.json` when `can_bus/` exists, using the LAST message at or before the
  keyframe timestamp (never the next one: that would read the future): speed = vel[0] (signed, forward), accel =
  accel[0], yaw_rate = rotation_rate[2]. A message older than CAN_MAX_AGE_US, or a scene without a CAN file, falls
  back to finite differences of keyframe poses: speed = forward component (along the heading at k) of
  (p_k - p_{k-1}) / dt, accel = speed difference over dt, yaw_rate = wrapped yaw difference over dt. These look
  backward; only the first keyframe of a scene, which has no past, uses the next keyframe instead (so accel is
  ~0 at the first two keyframes, and a one-keyframe scene gets zeros). Backward differences lag half a step.
- Agents: annotations whose category starts with `vehicle.` or `human.`, mapped by CATEGORY_MAP (police car
  -> car, ambulance -> truck, every human.pedestrian.* -> pedestrian; names it lacks, such as vehicle.ego, are
  skipped). size = [length, width] (nuScenes stores [w, l, h]). An agent's future at step k is the same
  instance's annotation in keyframe i+k (matched by instance, so an occluded step is None instead of shifting
  the rest), or None after the scene ends.
- Images: `path` is os.path.relpath from the output directory to the nuScenes file, so no image is copied; moving
  the output directory or the dataroot breaks the links (re-run the converter). CAM_FRONT by default, the six
  cameras with --all-cameras.
- Splits: v1.0-mini uses the devkit's mini_train (8 scenes) and mini_val (scene-0103, scene-0916). The
  v1.0-trainval train/val lists (700 / 150 scenes: `train` and `val` in nuscenes-devkit
  `python-sdk/nuscenes/utils/splits.py`) are not bundled; pass them with --scenes FILE, one scene name per
  line (`#` starts a comment). --scenes also overrides the mini lists; --split then only names the output.
"""

from __future__ import annotations

import argparse
import bisect
import json
import math
import os
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .meta_action import derive_command, derive_meta_action
from .quaternion import EgoFrame, quat_to_matrix, wrap_angle
from .schema import (
    N_FUTURE,
    N_HISTORY,
    Agent,
    DataError,
    PlanningSample,
    atomic_write_text,
    read_text,
    same_file,
    write_jsonl,
)
from .schema import read_json as _read_json_file

VERSIONS = ("v1.0-mini", "v1.0-trainval")
TABLES = ("scene", "log", "sample", "sample_data", "ego_pose", "calibrated_sensor", "sensor", "sample_annotation",
          "instance", "category")
CAMERAS = ("CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT", "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT")
POSE_CHANNELS = ("LIDAR_TOP", "CAM_FRONT")
MINI_SPLITS = {
    "train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757", "scene-0796", "scene-1077", "scene-1094",
              "scene-1100"),
    "val": ("scene-0103", "scene-0916"),
}
# nuScenes category name (prefix) -> data.schema category. Longest prefix wins.
CATEGORY_MAP = {
    "vehicle.car": "car", "vehicle.emergency.police": "car", "vehicle.truck": "truck",
    "vehicle.emergency.ambulance": "truck", "vehicle.bus": "bus", "vehicle.trailer": "trailer",
    "vehicle.construction": "construction_vehicle", "vehicle.motorcycle": "motorcycle",
    "vehicle.bicycle": "bicycle", "human.pedestrian": "pedestrian",
}
# CAN pose messages come at 50 Hz; one older than this means the bus dropped out around the keyframe.
CAN_MAX_AGE_US = 500_000
ROUND = 4  # decimals written: 0.1 mm, 1e-4 rad


def warn(msg: str) -> None:
    print(f"drive-r1: warning: {msg}", file=sys.stderr)


def map_category(name: str) -> str | None:
    """data.schema category for a nuScenes category name; None for anything that is not a vehicle or a human."""
    if not (name.startswith("vehicle.") or name.startswith("human.")):
        return None
    best = max((p for p in CATEGORY_MAP if name == p or name.startswith(p + ".")), key=len, default=None)
    return CATEGORY_MAP[best] if best else None


def read_json(path: Path, what: str) -> Any:
    """A whole-file JSON document; 'PATH: missing WHAT', a directory, non-UTF-8 bytes and bad JSON are one-line
    DataErrors (`data.schema.read_json`)."""
    return _read_json_file(path, f"missing {what}")


class Table:
    """One nuScenes table indexed by token. Every lookup names this file, the token and who referenced it."""

    def __init__(self, path: Path, rows: Any):
        self.path, self.name = path, path.stem
        if not isinstance(rows, list):
            raise DataError(f"{path}: expected a JSON list of records, got {type(rows).__name__}")
        self.rows: dict[str, dict] = {}
        for i, r in enumerate(rows):
            if not isinstance(r, dict) or not isinstance(r.get("token"), str):
                raise DataError(f"{path}: record {i}: missing string field 'token'")
            if r["token"] in self.rows:
                raise DataError(f"{path}: record {i}: duplicate token {r['token']!r} (a token names one record)")
            self.rows[r["token"]] = r

    def get(self, token: Any, ref: str) -> dict:
        rec = self.rows.get(token) if isinstance(token, str) else None
        if rec is None:
            raise DataError(f"{self.path}: token {token!r} (from {ref}) not found")
        return rec

    def field(self, rec: dict, name: str) -> Any:
        if name not in rec:
            raise DataError(f"{self.path}: record {rec['token']!r}: missing field {name!r}")
        return rec[name]

    def text(self, rec: dict, name: str) -> str:
        """A field that must be a string (a name, a channel, a file name, a token used as a key)."""
        v = self.field(rec, name)
        if not isinstance(v, str):
            raise DataError(f"{self.path}: record {rec['token']!r}: field {name!r}: expected a string, got {v!r:.80}")
        return v

    def relative_path(self, rec: dict, name: str) -> str:
        """A file name under the dataroot: a string that is not absolute and never steps up ('..'), since the
        dataroot joined with '/etc/x' or '../x' names a file outside it."""
        v = self.text(rec, name)
        parts = v.replace("\\", "/").split("/")
        if not v or v.startswith("/") or ".." in parts:
            raise DataError(f"{self.path}: record {rec['token']!r}: field {name!r}: expected a path inside the "
                            f"dataroot, got {v!r:.80}")
        return v

    def flag(self, rec: dict, name: str) -> bool:
        """A field that must be a JSON true / false (a string such as "no" would read as true)."""
        v = self.field(rec, name)
        if not isinstance(v, bool):
            raise DataError(f"{self.path}: record {rec['token']!r}: field {name!r}: expected true or false, "
                            f"got {v!r:.80}")
        return v

    def vec(self, rec: dict, name: str, n: int) -> list[float]:
        v = self.field(rec, name)
        if not isinstance(v, list) or len(v) != n or not all(_finite(c) for c in v):
            raise DataError(f"{self.path}: record {rec['token']!r}: field {name!r}: expected {n} numbers, "
                            f"got {v!r}")
        return [float(c) for c in v]

    def num(self, rec: dict, name: str) -> float:
        v = self.field(rec, name)
        if not _finite(v):
            raise DataError(f"{self.path}: record {rec['token']!r}: field {name!r}: expected a number, got {v!r}")
        return float(v)


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


class NuScenesDB:
    """The tables of one nuScenes version plus the indexes the devkit would build (sample -> key-frame data)."""

    def __init__(self, dataroot: str | os.PathLike, version: str):
        self.dataroot = Path(dataroot)
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            raise DataError(f"{self.table_dir}: no such directory (expected the nuScenes {version} tables)")
        self.t = {name: Table(self.table_dir / f"{name}.json",
                              read_json(self.table_dir / f"{name}.json", "nuScenes table"))
                  for name in TABLES}
        sd, cs, sensor, sample = (self.t[k] for k in ("sample_data", "calibrated_sensor", "sensor", "sample"))
        self.keyframe_data: dict[str, dict[str, dict]] = {}  # sample token -> channel -> sample_data record
        for rec in sd.rows.values():
            if not sd.flag(rec, "is_key_frame"):
                continue
            calib = cs.get(sd.field(rec, "calibrated_sensor_token"),
                           f"sample_data {rec['token']}.calibrated_sensor_token")
            sens = sensor.get(cs.field(calib, "sensor_token"), f"calibrated_sensor {calib['token']}.sensor_token")
            s_tok = sd.field(rec, "sample_token")
            sample.get(s_tok, f"sample_data {rec['token']}.sample_token")
            self.keyframe_data.setdefault(s_tok, {})[sensor.text(sens, "channel")] = rec
        ann = self.t["sample_annotation"]
        self.anns_by_sample: dict[str, dict[str, dict]] = {}  # sample token -> instance token -> annotation
        for rec in ann.rows.values():
            s_tok = ann.field(rec, "sample_token")
            sample.get(s_tok, f"sample_annotation {rec['token']}.sample_token")
            by_instance = self.anns_by_sample.setdefault(s_tok, {})
            inst = ann.text(rec, "instance_token")
            if inst in by_instance:
                raise DataError(f"{ann.path}: records {by_instance[inst]['token']!r} and {rec['token']!r} both "
                                f"annotate instance {inst!r} in sample {s_tok!r}")
            by_instance[inst] = rec
        self.scene_by_name = {self.t["scene"].text(r, "name"): r for r in self.t["scene"].rows.values()}
        self._keyframes: dict[str, list[str]] = {}

    def keyframes(self, scene: dict) -> list[str]:
        """The scene's sample tokens in time order, following `next` from first_sample_token."""
        tok = scene["token"]
        if tok not in self._keyframes:
            scenes, samples = self.t["scene"], self.t["sample"]
            self.t["log"].get(scenes.field(scene, "log_token"), f"scene {tok}.log_token")
            out, cur, ref = [], scenes.field(scene, "first_sample_token"), f"scene {tok}.first_sample_token"
            while cur != "":
                rec = samples.get(cur, ref)
                if samples.field(rec, "scene_token") != tok or len(out) > len(samples.rows):
                    raise DataError(f"{samples.path}: sample {cur!r}: the `next` chain of scene {tok!r} leaves it")
                out.append(cur)
                cur, ref = samples.field(rec, "next"), f"sample {cur}.next"
            self._keyframes[tok] = out
        return self._keyframes[tok]

    def keyframe_record(self, sample_token: str, channel: str) -> dict:
        rec = self.keyframe_data.get(sample_token, {}).get(channel)
        if rec is None:
            raise DataError(f"{self.t['sample_data'].path}: sample {sample_token!r} has no key-frame {channel} "
                            "data")
        return rec

    def ego_pose(self, sample_token: str) -> tuple[EgoFrame, float]:
        """(frame, timestamp in us) of the ego at this keyframe."""
        have = self.keyframe_data.get(sample_token, {})
        channel = next((c for c in POSE_CHANNELS if c in have), POSE_CHANNELS[0])
        sd = self.keyframe_record(sample_token, channel)
        poses = self.t["ego_pose"]
        pose = poses.get(self.t["sample_data"].field(sd, "ego_pose_token"),
                         f"sample_data {sd['token']}.ego_pose_token")
        frame = EgoFrame(poses.vec(pose, "translation", 3), _unit(poses, pose))
        return frame, poses.num(pose, "timestamp")

    def category(self, ann: dict) -> str:
        inst = self.t["instance"].get(ann["instance_token"], f"sample_annotation {ann['token']}.instance_token")
        cat = self.t["category"].get(self.t["instance"].field(inst, "category_token"),
                                     f"instance {inst['token']}.category_token")
        return self.t["category"].text(cat, "name")


def _unit(table: Table, rec: dict) -> list[float]:
    q = table.vec(rec, "rotation", 4)
    if not sum(c * c for c in q) > 1e-12:
        raise DataError(f"{table.path}: record {rec['token']!r}: field 'rotation': zero quaternion")
    return q


class CanBus:
    """`can_bus/{scene}_pose.json`, loaded once per scene. status() is None where there is no usable message."""

    FIELDS = ("utime", "vel", "accel", "rotation_rate")

    def __init__(self, dataroot: Path):
        self.dir = dataroot / "can_bus"
        self.present = self.dir.is_dir()
        self._cache: dict[str, tuple[list[float], list[dict]] | None] = {}

    def _load(self, scene_name: str) -> tuple[list[float], list[dict]] | None:
        if scene_name not in self._cache:
            path = self.dir / f"{scene_name}_pose.json"
            if not (self.present and path.exists()):  # a directory or a non-UTF-8 file there is an error
                self._cache[scene_name] = None
            else:
                msgs = read_json(path, "CAN bus file")
                if not isinstance(msgs, list):
                    raise DataError(f"{path}: expected a JSON list of messages")
                for i, m in enumerate(msgs):
                    for k in self.FIELDS:
                        v = m.get(k) if isinstance(m, dict) else None
                        vec3 = isinstance(v, list) and len(v) == 3 and all(map(_finite, v))
                        ok = _finite(v) if k == "utime" else vec3
                        if not ok:
                            raise DataError(f"{path}: message {i}: field {k!r}: missing or malformed, got {v!r}")
                msgs = sorted(msgs, key=lambda m: m["utime"])
                self._cache[scene_name] = ([float(m["utime"]) for m in msgs], msgs)
        return self._cache[scene_name]

    def status(self, scene_name: str, utime: float) -> dict[str, float] | None:
        loaded = self._load(scene_name)
        if loaded is None:
            return None
        times, msgs = loaded
        i = bisect.bisect_right(times, utime) - 1  # last message with utime <= keyframe time
        if i < 0 or utime - times[i] > CAN_MAX_AGE_US:
            return None
        m = msgs[i]
        return {"speed": m["vel"][0], "accel": m["accel"][0], "yaw_rate": m["rotation_rate"][2]}


def finite_difference_status(frames: Sequence[EgoFrame], times: Sequence[float], i: int,
                             where: str = "ego_pose") -> dict[str, float]:
    """Ego status at keyframe i from keyframe poses alone (see the module docstring). times in microseconds;
    `where` names the source when two keyframes share a timestamp."""
    n = len(frames)

    def dt(a: int, b: int) -> float:
        d = (times[b] - times[a]) * 1e-6
        if not d > 0:
            raise DataError(f"{where}: keyframe timestamps {times[a]:.0f} and {times[b]:.0f} are not increasing")
        return d

    def pair(k: int) -> tuple[int, int] | None:  # the step used for quantities at k: backward, else forward
        if k >= 1:
            return k - 1, k
        return (k, k + 1) if k + 1 < n else None

    def speed(k: int) -> float:
        p = pair(k)
        if p is None:
            return 0.0
        a, b = p
        d = frames[b].t[:2] - frames[a].t[:2]
        heading = np.array([math.cos(frames[k].yaw), math.sin(frames[k].yaw)])
        return float(d @ heading) / dt(a, b)

    p = pair(i)
    if p is None:
        return {"speed": 0.0, "accel": 0.0, "yaw_rate": 0.0}
    a, b = p
    return {
        "speed": speed(i),
        "accel": (speed(b) - speed(a)) / dt(a, b),
        "yaw_rate": wrap_angle(frames[b].yaw - frames[a].yaw) / dt(a, b),
    }


def _r(v: float) -> float:
    return round(float(v), ROUND) + 0.0  # + 0.0 turns -0.0 into 0.0


class Converter:
    """Turns nuScenes keyframes into PlanningSamples. `sample()` serves single keyframes (the DriveLM join)."""

    def __init__(self, db: NuScenesDB, out_dir: str | os.PathLike, cameras: Sequence[str] = ("CAM_FRONT",),
                 check_images: bool = True):
        self.db, self.out_dir, self.cameras, self.check_images = db, Path(out_dir), tuple(cameras), check_images
        self.can = CanBus(db.dataroot)
        self.stats = {"samples": 0, "status_can": 0, "status_fd": 0, "masked_future_points": 0, "agents": 0}
        # Annotation token -> validated (global centre [3], heading [3]). An annotation is placed up to 7 times
        # (as a current box and as a future of 6 earlier keyframes); kept for one scene at a time.
        self._geom: dict[str, tuple[list[float], np.ndarray]] = {}
        self._geom_scene = ""

    def _enter(self, scene: dict) -> None:
        if scene["token"] != self._geom_scene:
            self._geom.clear()
            self._geom_scene = scene["token"]

    def scene_samples(self, scene: dict) -> list[PlanningSample]:
        self._enter(scene)
        keys = self.db.keyframes(scene)
        poses = [self.db.ego_pose(k) for k in keys]
        return [self._convert(scene, keys, poses, i) for i in range(len(keys))]

    def sample(self, sample_token: str, ref: str) -> PlanningSample:
        rec = self.db.t["sample"].get(sample_token, ref)
        scene_token = self.db.t["sample"].field(rec, "scene_token")
        scene = self.db.t["scene"].get(scene_token, f"sample {sample_token}.scene_token")
        self._enter(scene)
        keys = self.db.keyframes(scene)
        if sample_token not in keys:
            raise DataError(f"{self.db.t['sample'].path}: sample {sample_token!r} is not on the `next` chain of "
                            f"its scene {scene['token']!r}")
        i = keys.index(sample_token)
        poses = [self.db.ego_pose(k) for k in keys[max(0, i - N_HISTORY): i + N_FUTURE + 1]]
        lo = max(0, i - N_HISTORY)
        return self._convert(scene, keys[lo: i + N_FUTURE + 1], poses, i - lo)

    def _convert(self, scene: dict, keys: list[str], poses: list[tuple[EgoFrame, float]],
                 i: int) -> PlanningSample:
        frames, times = [p[0] for p in poses], [p[1] for p in poses]
        ego = frames[i]
        n = len(keys)
        centres = np.array([f.t for f in frames])  # [n, 3] global ego positions
        local = ego.points(centres)  # [n, 2]
        past = [local[k].tolist() for k in range(max(0, i - N_HISTORY), i)]
        history = [past[0]] * (N_HISTORY - len(past)) + past if past else [[0.0, 0.0]] * N_HISTORY
        future, mask = [], []
        for k in range(i + 1, i + 1 + N_FUTURE):
            future.append(local[k].tolist() if k < n else [0.0, 0.0])
            mask.append(1 if k < n else 0)
        history = [[_r(x), _r(y)] for x, y in history]
        future = [[_r(x), _r(y)] for x, y in future]

        name = scene["name"]
        status = self.can.status(name, self.db.t["sample"].num(self.db.t["sample"].rows[keys[i]], "timestamp"))
        self.stats["status_can" if status is not None else "status_fd"] += 1
        if status is None:
            status = finite_difference_status(frames, times, i, f"{self.db.t['ego_pose'].path} ({name})")
        self.stats["samples"] += 1
        self.stats["masked_future_points"] += mask.count(0)
        agents = self._agents(keys, i, ego)
        self.stats["agents"] += len(agents)
        return PlanningSample(
            id=keys[i], scene=name, images=self._images(keys[i]), ego_history=history,
            ego_status={k: _r(v) for k, v in status.items()}, command=derive_command(future, mask),
            future=future, future_mask=mask, meta_action=derive_meta_action(future, mask), agents=agents,
            root=str(self.out_dir),
        )

    def _images(self, sample_token: str) -> list[dict[str, str]]:
        out = []
        for cam in self.cameras:
            sd = self.db.keyframe_record(sample_token, cam)
            path = self.db.dataroot / self.db.t["sample_data"].relative_path(sd, "filename")
            if self.check_images and path.is_dir():
                raise DataError(f"{path}: image of sample {sample_token!r} ({cam}) is a directory, not a file")
            if self.check_images and not path.is_file():
                raise DataError(f"{path}: image of sample {sample_token!r} ({cam}) does not exist "
                                "(pass --skip-image-check to convert without the blobs)")
            out.append({"camera": cam, "path": os.path.relpath(path, self.out_dir)})
        return out

    def _geometry(self, ann: dict) -> tuple[list[float], np.ndarray]:
        g = self._geom.get(ann["token"])
        if g is None:
            ann_t = self.db.t["sample_annotation"]
            g = (ann_t.vec(ann, "translation", 3), quat_to_matrix(_unit(ann_t, ann))[:, 0])
            self._geom[ann["token"]] = g
        return g

    def _agents(self, keys: list[str], i: int, ego: EgoFrame) -> list[Agent]:
        now = self.db.anns_by_sample.get(keys[i], {})
        later = [self.db.anns_by_sample.get(keys[k], {}) if k < len(keys) else {}
                 for k in range(i + 1, i + 1 + N_FUTURE)]
        tracks = []  # (instance, category, annotation now, [annotation or None] x 6)
        for inst in sorted(now):
            cat = map_category(self.db.category(now[inst]))
            if cat is not None:
                tracks.append((inst, cat, [now[inst]] + [step.get(inst) for step in later]))
        present = [a for _, _, track in tracks for a in track if a is not None]
        if not present:
            return []
        geom = [self._geometry(a) for a in present]
        xy = ego.points(np.array([g[0] for g in geom]))  # [m, 2], all boxes of this sample at once
        yaw = ego.heading_yaws(np.array([g[1] for g in geom]))  # [m]
        poses = iter((np.round(np.column_stack([xy, yaw]), ROUND) + 0.0).tolist())  # + 0.0: no -0.0
        agents = []
        for inst, cat, track in tracks:
            placed = [next(poses) if a is not None else None for a in track]
            size = _box_size(self.db.t["sample_annotation"], track[0])
            agents.append(Agent(id=inst, category=cat, size=size, pose=placed[0], future=placed[1:]))
        return agents


def _box_size(table: Table, ann: dict) -> list[float]:
    """The schema's [length, width] of an annotation's box (nuScenes stores [w, l, h]), rounded as written; both
    must be > 0, as data.schema requires of every agent."""
    size = table.vec(ann, "size", 3)
    length, w = _r(size[1]), _r(size[0])
    if not (length > 0 and w > 0):
        raise DataError(f"{table.path}: record {ann['token']!r}: field 'size': expected a width and length > 0 m, "
                        f"got {size!r}")
    return [length, w]


def split_scenes(db: NuScenesDB, version: str, split: str, scenes_file: str | None) -> list[dict]:
    """The scene records to convert, in name order."""
    scene_path = db.t["scene"].path
    if scenes_file is not None:
        names, seen = [], set()
        path = Path(scenes_file)
        for lineno, line in enumerate(read_text(path, "no such scenes file").splitlines(), 1):
            name = line.split("#", 1)[0].strip()
            if not name:
                continue
            if name not in db.scene_by_name:
                raise DataError(f"{path}:{lineno}: scene {name!r} is not in {scene_path}")
            if name in seen:
                raise DataError(f"{path}:{lineno}: scene {name!r} is listed twice")
            seen.add(name)
            names.append(name)
        if not names:
            raise DataError(f"{path}: lists no scenes")
    elif version == "v1.0-mini":
        names = [n for n in MINI_SPLITS[split] if n in db.scene_by_name]
        if len(names) < len(MINI_SPLITS[split]):
            warn(f"{len(MINI_SPLITS[split]) - len(names)} of the {len(MINI_SPLITS[split])} mini_{split} scenes "
                 f"are not in {scene_path}")
    else:
        raise DataError(
            f"--version {version} --split {split} needs --scenes FILE: the official 700 train / 150 val scene "
            "lists (nuscenes-devkit python-sdk/nuscenes/utils/splits.py) are not bundled; write one name per line"
        )
    return [db.scene_by_name[n] for n in sorted(names)]


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 data nuscenes", description=__doc__.splitlines()[0])
    ap.add_argument("--dataroot", required=True, help="nuScenes root (holds v1.0-*/, samples/, optional can_bus/)")
    ap.add_argument("--version", required=True, choices=VERSIONS)
    ap.add_argument("--split", required=True, choices=("train", "val"), help="also names the output file")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--all-cameras", action="store_true", help="all six cameras instead of CAM_FRONT")
    ap.add_argument("--scenes", help="file with one scene name per line; overrides the split's scene list")
    ap.add_argument("--skip-image-check", action="store_true", help="do not require the image files to exist")
    args = ap.parse_args(argv)

    out = Path(args.out)
    jsonl, meta_json = out / f"{args.split}.jsonl", out / f"{args.split}.meta.json"
    for path in (jsonl, meta_json):
        if args.scenes is not None and same_file(path, args.scenes):
            raise DataError(f"{path}: would overwrite --scenes {args.scenes} (the input is never overwritten)")
    db = NuScenesDB(args.dataroot, args.version)
    scenes = split_scenes(db, args.version, args.split, args.scenes)
    conv = Converter(db, out, CAMERAS if args.all_cameras else ("CAM_FRONT",), not args.skip_image_check)
    samples = [s for scene in scenes for s in conv.scene_samples(scene)]
    if not samples:  # nothing is written: an empty dataset would only fail later, in a command that reads it
        src = f"--scenes {args.scenes}" if args.scenes else f"the {args.version} {args.split} split"
        raise DataError(f"{args.dataroot}: no key frames in the {len(scenes)} scenes of {src}, so no planning samples")
    write_jsonl(jsonl, samples)
    meta = {"source": "nuscenes", "version": args.version, "split": args.split, "scenes": len(scenes),
            "scenes_file": args.scenes, "cameras": list(conv.cameras), **conv.stats}
    atomic_write_text(meta_json, json.dumps(meta, indent=2) + "\n")
    print(f"wrote {len(samples)} samples from {len(scenes)} scenes to {jsonl} "
          f"(ego status: {conv.stats['status_can']} CAN bus, {conv.stats['status_fd']} finite differences)")
    return 0


__all__ = ["NuScenesDB", "Converter", "CanBus", "finite_difference_status", "map_category", "split_scenes",
           "read_json", "warn", "main", "CAMERAS", "MINI_SPLITS", "CATEGORY_MAP"]
