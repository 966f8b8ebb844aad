"""A tiny nuScenes-format dataset written by the tests, with poses chosen so every expected number is hand-computable.

Scene A `scene-0061` (mini_train), 8 keyframes 0.5 s apart. The ego faces global +y (yaw 90 deg) at (100, 200 + 2k).
  CAN bus messages around the keyframes (see CAN_A). Agents at keyframe 4 (ego at (100, 208)):
    car    (97, 218) yaw 180 deg, size w 2.0 l 4.5; also at keyframes 5 (97, 221) and 7 (97, 224), not at 6
    ped    (101, 206) yaw 0, size w 0.6 l 0.8; also at keyframe 5, same place
    bus    (100, 230) yaw 90 deg (vehicle.bus.rigid), size w 3 l 12
    barrier (movable_object.barrier), not an agent
Scene B `scene-0103` (mini_val), 6 keyframes, ego faces global -y at (50, 20 - s_k), s = 0, 3, 5.5, 7.5, 9, 10;
  the yaw turns by +0.1 rad at keyframe 4. No CAN file.
Scene C `scene-0553` (mini_train), a single keyframe with camera data only (no LIDAR_TOP).
Camera sample_data carry their own ego poses 0.3 m off the lidar's, so using the wrong one shows.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from data.nuscenes import CAMERAS

VERSION = "v1.0-mini"
T0 = {"A": 1_000_000_000_000, "B": 2_000_000_000_000, "C": 3_000_000_000_000}
STEP_US = 500_000
S_B = [0.0, 3.0, 5.5, 7.5, 9.0, 10.0]
# (offset from keyframe k's time in us, keyframe k, vel x, accel x, yaw rate)
CAN_A = [(100_000, 0, 3.0, 0.2, 0.0), (0, 2, 7.0, -1.0, -0.2), (20_000, 2, 5.0, 0.3, 0.05),
         (-40_000, 4, 4.0, 0.5, 0.1), (10_000, 4, 9.0, 3.0, 0.7)]


def quat_yaw(yaw: float) -> list[float]:
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


def ego_a(k: int) -> tuple[list[float], float]:
    return [100.0, 200.0 + 2.0 * k, 0.0], math.pi / 2


def ego_b(k: int) -> tuple[list[float], float]:
    return [50.0, 20.0 - S_B[k], 0.0], -math.pi / 2 + (0.1 if k >= 4 else 0.0)


def tiny_jpeg() -> bytes:
    """A 16x9 JPEG (nuScenes' cameras are 16:9): the fixture's camera files are images, as the readers check."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    Image.new("RGB", (16, 9), (90, 120, 160)).save(buf, format="JPEG")
    return buf.getvalue()


def build(root: Path) -> Path:
    """Write the dataset under root (the dataroot) and return root."""
    t: dict[str, list[dict]] = {n: [] for n in ("scene", "log", "sample", "sample_data", "ego_pose",
                                                "calibrated_sensor", "sensor", "sample_annotation", "instance",
                                                "category")}
    t["log"].append({"token": "log-0", "location": "singapore-onenorth", "vehicle": "n015", "date_captured": "x",
                     "logfile": "x"})
    for ch in ("LIDAR_TOP",) + CAMERAS:
        t["sensor"].append({"token": f"sensor-{ch}", "channel": ch, "modality": "lidar" if "LIDAR" in ch else "camera"})
        t["calibrated_sensor"].append({"token": f"cs-{ch}", "sensor_token": f"sensor-{ch}", "translation": [0, 0, 0],
                                       "rotation": [1, 0, 0, 0], "camera_intrinsic": []})
    for name in ("vehicle.car", "human.pedestrian.adult", "vehicle.bus.rigid", "movable_object.barrier"):
        t["category"].append({"token": f"cat-{name}", "name": name, "description": ""})

    def pose(token: str, xyz: list[float], yaw: float, ts: int) -> None:
        t["ego_pose"].append({"token": token, "translation": xyz, "rotation": quat_yaw(yaw), "timestamp": ts})

    def scene(key: str, name: str, n: int, ego, lidar: bool = True) -> None:
        tokens = [f"s-{key}-{k}" for k in range(n)]
        t["scene"].append({"token": f"scene-{key}", "name": name, "log_token": "log-0", "nbr_samples": n,
                           "first_sample_token": tokens[0], "last_sample_token": tokens[-1], "description": ""})
        for k, tok in enumerate(tokens):
            ts = T0[key] + k * STEP_US
            t["sample"].append({"token": tok, "timestamp": ts, "scene_token": f"scene-{key}",
                                "prev": tokens[k - 1] if k else "", "next": tokens[k + 1] if k + 1 < n else ""})
            xyz, yaw = ego(k)
            channels = (("LIDAR_TOP",) if lidar else ()) + CAMERAS
            for ch in channels:
                off = 0.0 if ch == "LIDAR_TOP" else 0.3
                pose(f"ep-{tok}-{ch}", [xyz[0] + off, xyz[1] + off, xyz[2]], yaw, ts)
                ext = "pcd.bin" if ch == "LIDAR_TOP" else "jpg"
                fname = f"samples/{ch}/{name}__{ch}__{ts}.{ext}"
                t["sample_data"].append({"token": f"sd-{tok}-{ch}", "sample_token": tok, "ego_pose_token":
                                         f"ep-{tok}-{ch}", "calibrated_sensor_token": f"cs-{ch}", "timestamp": ts,
                                         "fileformat": ext, "is_key_frame": True, "height": 0, "width": 0,
                                         "filename": fname, "prev": "", "next": ""})
                (root / fname).parent.mkdir(parents=True, exist_ok=True)
                (root / fname).write_bytes(b"\0" if ch == "LIDAR_TOP" else tiny_jpeg())
            if lidar:  # a sweep between keyframes: never a keyframe pose
                pose(f"ep-{tok}-sweep", [0.0, 0.0, 0.0], 0.0, ts + 50_000)
                t["sample_data"].append({"token": f"sd-{tok}-sweep", "sample_token": tok, "ego_pose_token":
                                         f"ep-{tok}-sweep", "calibrated_sensor_token": "cs-LIDAR_TOP",
                                         "timestamp": ts + 50_000, "fileformat": "pcd", "is_key_frame": False,
                                         "height": 0, "width": 0, "filename": "sweeps/x.pcd", "prev": "",
                                         "next": ""})

    scene("A", "scene-0061", 8, ego_a)
    scene("B", "scene-0103", 6, ego_b)
    scene("C", "scene-0553", 1, lambda k: ([0.0, 0.0, 0.0], 0.0), lidar=False)

    tracks = {  # instance -> (category, nuScenes size [w, l, h], {keyframe: (x, y, yaw)})
        "inst-car": ("vehicle.car", [2.0, 4.5, 1.6], {4: (97, 218, math.pi), 5: (97, 221, math.pi),
                                                      7: (97, 224, math.pi)}),
        "inst-ped": ("human.pedestrian.adult", [0.6, 0.8, 1.7], {4: (101, 206, 0.0), 5: (101, 206, 0.0)}),
        "inst-bus": ("vehicle.bus.rigid", [3.0, 12.0, 3.5], {4: (100, 230, math.pi / 2)}),
        "inst-barrier": ("movable_object.barrier", [0.5, 2.0, 1.0], {4: (102, 210, 0.0)}),
    }
    for inst, (cat, size, steps) in tracks.items():
        anns = [f"ann-{inst}-{k}" for k in sorted(steps)]
        t["instance"].append({"token": inst, "category_token": f"cat-{cat}", "nbr_annotations": len(anns),
                              "first_annotation_token": anns[0], "last_annotation_token": anns[-1]})
        for j, k in enumerate(sorted(steps)):
            x, y, yaw = steps[k]
            t["sample_annotation"].append({
                "token": anns[j], "sample_token": f"s-A-{k}", "instance_token": inst, "visibility_token": "4",
                "attribute_tokens": [], "translation": [x, y, 0.8], "size": size, "rotation": quat_yaw(yaw),
                "prev": anns[j - 1] if j else "", "next": anns[j + 1] if j + 1 < len(anns) else "",
                "num_lidar_pts": 10, "num_radar_pts": 0})

    tables = root / VERSION
    tables.mkdir(parents=True, exist_ok=True)
    for name, rows in t.items():
        (tables / f"{name}.json").write_text(json.dumps(rows, indent=1), encoding="utf-8")
    can = root / "can_bus"
    can.mkdir(exist_ok=True)
    msgs = [{"utime": T0["A"] + k * STEP_US + off, "pos": [0, 0, 0], "orientation": [1, 0, 0, 0],
             "vel": [v, 0.1, 0.0], "accel": [a, 0.0, 9.8], "rotation_rate": [0.0, 0.0, w]}
            for off, k, v, a, w in CAN_A]
    (can / "scene-0061_pose.json").write_text(json.dumps(msgs), encoding="utf-8")
    return root


def test_fixture_is_self_consistent(tmp_path):
    root = build(tmp_path)
    samples = json.loads((root / VERSION / "sample.json").read_text())
    assert len(samples) == 8 + 6 + 1
    for rec in json.loads((root / VERSION / "ego_pose.json").read_text()):
        assert abs(sum(c * c for c in rec["rotation"]) - 1.0) < 1e-12
