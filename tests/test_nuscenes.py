"""nuScenes reader on the hand-computable fixture (tests/test_nuscenes_fixture.py). Expected values are worked out
by hand in the comments, from the poses in the fixture's docstring."""

from __future__ import annotations

import json
import math
import os
import shutil

import pytest
from test_nuscenes_fixture import VERSION, build

from data.nuscenes import map_category
from data.schema import read_samples
from drive_r1.cli import main as cli

TOL = 1.5e-4  # outputs are rounded to 4 decimals


def approx(v):
    return pytest.approx(v, abs=TOL)


def convert(tmp_path, split="train", *extra, dataroot=None):
    root = dataroot or build(tmp_path / "nusc")
    out = tmp_path / "out"
    rc = cli(["data", "nuscenes", "--dataroot", str(root), "--version", VERSION, "--split", split,
              "--out", str(out), *extra])
    assert rc == 0
    return {s.id: s for s in read_samples(out / f"{split}.jsonl", check_images=True)}, out, root


@pytest.fixture(scope="module")
def train(tmp_path_factory):
    return convert(tmp_path_factory.mktemp("train"))


@pytest.fixture(scope="module")
def val(tmp_path_factory):
    return convert(tmp_path_factory.mktemp("val"), "val")[0]


def test_split_keeps_every_keyframe_of_the_split_scenes(train, val):
    samples, _, _ = train
    assert sorted(samples) == sorted([f"s-A-{k}" for k in range(8)] + ["s-C-0"])
    assert sorted(val) == [f"s-B-{k}" for k in range(6)]
    assert {s.scene for s in samples.values()} == {"scene-0061", "scene-0553"}


def test_rotated_ego_history_and_future(train):
    # Ego faces global +y at (100, 200 + 2k): forward is +y, so earlier keyframes sit at x = -2, -4, ... and y = 0.
    # Swapping the quaternion to [x, y, z, w] would read yaw 90 deg as a roll and put every point at x = 0.
    s = train[0]["s-A-4"]
    assert s.ego_history == [approx([-8, 0]), approx([-6, 0]), approx([-4, 0]), approx([-2, 0])]
    assert s.future == [approx([2, 0]), approx([4, 0]), approx([6, 0]), [0, 0], [0, 0], [0, 0]]
    assert s.future_mask == [1, 1, 1, 0, 0, 0]  # keyframes 5, 6, 7 exist; the scene ends after 7
    assert s.meta_action == {"lateral": "straight", "longitudinal": "keep speed"}  # 2 m every step
    assert s.command == "FORWARD"


def test_history_padding_at_scene_start(train):
    samples = train[0]
    assert samples["s-A-1"].ego_history == [approx([-2, 0])] * 4  # only keyframe 0 is in the past: repeated
    assert samples["s-A-0"].ego_history == [[0, 0]] * 4  # no past at all: the current position
    assert samples["s-A-0"].future == [approx([2 * k, 0]) for k in range(1, 7)]
    assert samples["s-A-0"].future_mask == [1] * 6


def test_scene_end_is_masked_not_dropped(train):
    last = train[0]["s-A-7"]
    assert last.future == [[0, 0]] * 6 and last.future_mask == [0] * 6
    assert last.meta_action == {"lateral": "straight", "longitudinal": "keep speed"}
    single = train[0]["s-C-0"]  # a one-keyframe scene with camera data only: CAM_FRONT gives the pose
    assert single.ego_history == [[0, 0]] * 4 and single.future_mask == [0] * 6
    assert single.ego_status == {"speed": 0.0, "accel": 0.0, "yaw_rate": 0.0}


def test_can_bus_uses_the_last_message_at_or_before_the_keyframe(train):
    samples = train[0]
    # CAN_A: keyframe 0 has no message before it and falls back to poses (2 m / 0.5 s forward = 4 m/s);
    # 1 -> the message 400 ms before; 2 -> the one exactly at it (not the one 20 ms after); 3 -> that one, 480 ms
    # old; 4 -> the one 40 ms before (not 10 ms after); 5 -> that one, 490 ms old; 6, 7 -> stale: poses again.
    expected = [(4.0, 0.0, 0.0), (3.0, 0.2, 0.0), (7.0, -1.0, -0.2), (5.0, 0.3, 0.05), (4.0, 0.5, 0.1),
                (9.0, 3.0, 0.7), (4.0, 0.0, 0.0), (4.0, 0.0, 0.0)]
    for k, (v, a, w) in enumerate(expected):
        st = samples[f"s-A-{k}"].ego_status
        assert (st["speed"], st["accel"], st["yaw_rate"]) == (approx(v), approx(a), approx(w)), k


def test_finite_difference_status_and_rotated_heading(val):
    # Scene B: no CAN file. s = 0, 3, 5.5, 7.5, 9, 10 m along the heading, 0.5 s apart.
    s2 = val["s-B-2"]
    assert s2.ego_status == {"speed": approx(5.0), "accel": approx(-2.0), "yaw_rate": approx(0.0)}  # (5 - 6) / 0.5
    assert s2.ego_history == [approx([-5.5, 0])] * 3 + [approx([-2.5, 0])]
    assert s2.future[:3] == [approx([2, 0]), approx([3.5, 0]), approx([4.5, 0])]
    assert s2.meta_action == {"lateral": "straight", "longitudinal": "decelerate"}  # steps 2, 1.5, 1 m
    assert val["s-B-0"].ego_status == {"speed": approx(6.0), "accel": approx(0.0), "yaw_rate": approx(0.0)}
    # Keyframe 4 turned +0.1 rad: yaw rate 0.1 / 0.5; the 1.5 m step projected on the new heading is 1.5 cos 0.1.
    s4 = val["s-B-4"]
    c, s = math.cos(0.1), math.sin(0.1)
    assert s4.ego_status == {"speed": approx(3 * c), "accel": approx((3 * c - 4.0) / 0.5), "yaw_rate": approx(0.2)}
    # The next 1 m step along global -y, seen from a frame turned 0.1 rad to the left, is ahead and to the right.
    assert s4.future[0] == approx([c, -s]) and s4.future_mask == [1, 0, 0, 0, 0, 0]
    assert s4.ego_history[-1] == approx([-1.5 * c, 1.5 * s])


def test_agents_in_the_rotated_ego_frame(train):
    agents = {a.id: a for a in train[0]["s-A-4"].agents}
    assert sorted(agents) == ["inst-bus", "inst-car", "inst-ped"]  # the barrier is not a vehicle or a human
    car = agents["inst-car"]
    # Global offset (-3, +10) from an ego facing +y: 10 m ahead, 3 m to the left; heading 180 - 90 = 90 deg.
    assert car.category == "car" and car.size == approx([4.5, 2.0])
    assert car.pose == approx([10, 3, math.pi / 2])
    assert car.future[0] == approx([13, 3, math.pi / 2]) and car.future[1] is None
    assert car.future[2] == approx([16, 3, math.pi / 2]) and car.future[3:] == [None, None, None]
    ped = agents["inst-ped"]
    # Offset (+1, -2): 2 m behind, 1 m to the right; heading 0 - 90 deg.
    assert ped.category == "pedestrian" and ped.size == approx([0.8, 0.6])
    assert ped.pose == approx([-2, -1, -math.pi / 2]) and ped.future[0] == approx([-2, -1, -math.pi / 2])
    assert ped.future[1:] == [None] * 5
    bus = agents["inst-bus"]
    assert bus.category == "bus" and bus.size == approx([12, 3]) and bus.pose == approx([22, 0, 0])
    assert train[0]["s-A-3"].agents == []


def test_image_paths_resolve_to_the_nuscenes_files(train, tmp_path):
    samples, out, root = train
    s = samples["s-A-4"]
    assert [im["camera"] for im in s.images] == ["CAM_FRONT"]
    expect = root / "samples/CAM_FRONT" / f"scene-0061__CAM_FRONT__{1_000_000_000_000 + 4 * 500_000}.jpg"
    assert os.path.samefile(out / s.images[0]["path"], expect)
    six, _, _ = convert(tmp_path, "train", "--all-cameras")
    assert [im["camera"] for im in six["s-A-4"].images] == ["CAM_FRONT", "CAM_FRONT_LEFT", "CAM_FRONT_RIGHT",
                                                            "CAM_BACK", "CAM_BACK_LEFT", "CAM_BACK_RIGHT"]
    meta = json.loads((out / "train.meta.json").read_text())
    assert (meta["samples"], meta["status_can"], meta["status_fd"]) == (9, 5, 4)


def test_category_map():
    assert map_category("vehicle.bus.bendy") == "bus"
    assert map_category("vehicle.emergency.police") == "car"
    assert map_category("vehicle.construction") == "construction_vehicle"
    assert map_category("human.pedestrian.stroller") == "pedestrian"
    assert map_category("vehicle.carx") is None and map_category("animal") is None


def test_trainval_needs_a_scenes_file(tmp_path, capsys):
    root = build(tmp_path / "nusc")
    shutil.move(root / VERSION, root / "v1.0-trainval")
    args = ["data", "nuscenes", "--dataroot", str(root), "--version", "v1.0-trainval", "--split", "val",
            "--out", str(tmp_path / "out")]
    assert cli(args) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "--scenes FILE" in err and "splits.py" in err
    scenes = tmp_path / "val_scenes.txt"
    scenes.write_text("# official val, abridged\nscene-0103\n")
    assert cli(args + ["--scenes", str(scenes)]) == 0
    assert [s.id for s in read_samples(tmp_path / "out/val.jsonl")] == [f"s-B-{k}" for k in range(6)]
    scenes.write_text("scene-0103\nscene-9999\n")
    assert cli(args + ["--scenes", str(scenes)]) == 2
    assert f"{scenes}:2: scene 'scene-9999'" in capsys.readouterr().err


def _break(root, table, edit):
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))


@pytest.mark.parametrize("case, expect", [
    ("missing_table", ["instance.json", "missing nuScenes table"]),
    ("broken_json", ["sample.json", "not valid JSON"]),
    ("dangling_ego_pose", ["ego_pose.json", "'nope'", "sd-s-A-0-LIDAR_TOP.ego_pose_token"]),
    ("dangling_instance", ["instance.json", "'nope'", "instance_token"]),
    ("bad_rotation", ["ego_pose.json", "'rotation'", "expected 4 numbers"]),
    ("broken_can", ["scene-0061_pose.json", "not valid JSON"]),
    ("missing_image", ["CAM_FRONT", "does not exist"]),
])
def test_bad_input_is_one_line_naming_the_file(tmp_path, capsys, case, expect):
    root = build(tmp_path / "nusc")
    if case == "missing_table":
        (root / VERSION / "instance.json").unlink()
    elif case == "broken_json":
        p = root / VERSION / "sample.json"
        p.write_text(p.read_text()[:-40])
    elif case == "dangling_ego_pose":
        _break(root, "sample_data", lambda rows: rows[0].update(ego_pose_token="nope"))
    elif case == "dangling_instance":
        _break(root, "sample_annotation", lambda rows: rows[0].update(instance_token="nope"))
    elif case == "bad_rotation":
        _break(root, "ego_pose", lambda rows: rows[0].update(rotation=[1, 0, 0]))
    elif case == "broken_can":
        (root / "can_bus/scene-0061_pose.json").write_text('[{"utime": 1')
    elif case == "missing_image":
        next((root / "samples/CAM_FRONT").glob("scene-0061*")).unlink()
    rc = cli(["data", "nuscenes", "--dataroot", str(root), "--version", VERSION, "--split", "train",
              "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert err[-1].startswith("drive-r1: error: ") and all(e in err[-1] for e in expect), err
    assert not (tmp_path / "out/train.jsonl").exists()


def test_missing_images_can_be_allowed(tmp_path):
    root = build(tmp_path / "nusc")
    shutil.rmtree(root / "samples")
    out = tmp_path / "out"
    assert cli(["data", "nuscenes", "--dataroot", str(root), "--version", VERSION, "--split", "val",
                "--out", str(out), "--skip-image-check"]) == 0
    assert len(read_samples(out / "val.jsonl")) == 6
