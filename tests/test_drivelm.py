"""DriveLM-nuScenes reader on a fixture in DriveLM's published structure, joined to the nuScenes fixture."""

from __future__ import annotations

import json

import pytest
from test_nuscenes_fixture import T0, build

from data.schema import read_samples
from drive_r1.cli import main as cli


def qa(q, a):
    return {"Q": q, "A": a, "C": None, "con_up": None, "con_down": None, "cluster": None, "layer": None}


def front(k: int) -> str:
    return f"../nuscenes/samples/CAM_FRONT/scene-0061__CAM_FRONT__{T0['A'] + k * 500_000}.jpg"


def key_frame(k: int) -> dict:
    return {
        "key_object_infos": {"<c1,CAM_FRONT,800.0,500.0>": {"Category": "Vehicle", "Status": "Moving",
                                                            "Visual_description": "White car.",
                                                            "2d_bbox": [700.0, 450.0, 900.0, 550.0]}},
        "QA": {
            "perception": [qa("What are the important objects in the current scene?", " There is a white car ahead. "),
                           qa("Is <c1,CAM_FRONT,800.0,500.0> moving?", "Yes.")],
            "prediction": [qa("What is the future state of <c1,CAM_FRONT,800.0,500.0>?", "Keep going straight.")],
            "planning": [qa("What actions could the ego vehicle take?", "Keep going at the same speed.")],
            "behavior": [qa("Predict the behavior of the ego vehicle.",
                            "The ego vehicle is going straight. The ego vehicle is driving fast.")],
        },
        "image_paths": {"CAM_FRONT": front(k), "CAM_BACK": "../nuscenes/samples/CAM_BACK/x.jpg"},
    }


def write_drivelm(path, frames: dict) -> None:
    path.write_text(json.dumps({"scene-A": {"scene_description": "The ego drives north.", "key_frames": frames}}))


def run(tmp_path, frames, *extra):
    root = build(tmp_path / "nuscenes")
    js = tmp_path / "v1_1_val_nus.json"
    write_drivelm(js, frames)
    out = tmp_path / "out"
    rc = cli(["data", "drivelm", "--json", str(js), "--nuscenes", str(root), "--out", str(out), *extra])
    return rc, out, root


def test_join_gives_nuscenes_trajectories_and_tagged_qa(tmp_path, capsys):
    rc, out, root = run(tmp_path, {"s-A-4": key_frame(4), "not-a-sample": key_frame(0), "s-A-0": key_frame(0)})
    assert rc == 0
    err = capsys.readouterr().err
    assert "skipped 1 of 3 key frames" in err and "not-a-sample" in err  # one warning line, with the count
    samples = read_samples(out / "v1_1_val_nus.jsonl", check_images=True)
    assert [s.id for s in samples] == ["s-A-4", "s-A-0"]  # file order, missing one skipped
    s = samples[0]
    # Same sample as the nuScenes reader's (tests/test_nuscenes.py works these numbers out by hand).
    assert s.scene == "scene-0061"
    assert s.ego_history == [[-8, 0], [-6, 0], [-4, 0], [-2, 0]]
    assert s.future == [[2, 0], [4, 0], [6, 0], [0, 0], [0, 0], [0, 0]] and s.future_mask == [1, 1, 1, 0, 0, 0]
    assert s.ego_status == {"speed": 4.0, "accel": 0.5, "yaw_rate": 0.1}
    assert {a.id for a in s.agents} == {"inst-bus", "inst-car", "inst-ped"}
    assert [(q["domain"], q["q"][:20], q["a"]) for q in s.qa] == [
        ("element recognition", "What are the importa", "There is a white car ahead."),
        ("element recognition", "Is <c1,CAM_FRONT,800", "Yes."),
        ("target attributes", "What is the future s", "Keep going straight."),
        ("ego decision", "What actions could t", "Keep going at the same speed."),
        ("ego decision", "Predict the behavior", "The ego vehicle is going straight. The ego vehicle is driving fast."),
    ]
    assert samples[1].future == [[2.0 * k, 0] for k in range(1, 7)] and samples[1].ego_history == [[0, 0]] * 4
    meta = json.loads((out / "v1_1_val_nus.meta.json").read_text())
    assert (meta["key_frames"], meta["skipped_missing_sample"], meta["qa"]) == (3, 1, 10)


def test_matches_the_nuscenes_reader_sample_for_sample(tmp_path):
    rc, out, root = run(tmp_path, {f"s-A-{k}": key_frame(k) for k in range(8)}, "--name", "dl")
    assert rc == 0
    assert cli(["data", "nuscenes", "--dataroot", str(root), "--version", "v1.0-mini", "--split", "train",
                "--out", str(out)]) == 0
    ref = {s.id: s.to_json() for s in read_samples(out / "train.jsonl")}
    for s in read_samples(out / "dl.jsonl"):
        got = s.to_json()
        assert got.pop("qa") and ref[s.id].pop("qa") == []
        assert got == ref[s.id], s.id


@pytest.mark.parametrize("frames, expect", [
    ({"not-a-sample": {}}, ["none of its 1 key frames"]),
    ({"not-a-sample": None}, ["key_frames.not-a-sample: expected an object"]),
    ({"s-B-0": {}}, ["s-B-0", "belongs to scene 'scene-B'"]),
    ({"s-A-4": {**key_frame(4), "image_paths": {"CAM_FRONT": front(3)}}}, ["image_paths.CAM_FRONT"]),
    ({"s-A-4": {**key_frame(4), "QA": {"perception": [{"Q": "q?", "A": 3}]}}}, ["QA.perception[0].A"]),
    ({"s-A-4": {**key_frame(4), "QA": {"motion": []}}}, ["unknown QA group 'motion'"]),
])
def test_bad_drivelm_input(tmp_path, capsys, frames, expect):
    rc, out, _ = run(tmp_path, frames)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("drive-r1: error: ") and "v1_1_val_nus.json" in err[-1]
    assert all(e in err[-1] for e in expect), err
    assert not (out / "v1_1_val_nus.jsonl").exists()


def test_broken_drivelm_json(tmp_path, capsys):
    root = build(tmp_path / "nuscenes")
    js = tmp_path / "train.json"
    js.write_text('{"scene-A": {"key_frames": ')
    assert cli(["data", "drivelm", "--json", str(js), "--nuscenes", str(root), "--out", str(tmp_path / "o")]) == 2
    assert f"{js}: not valid JSON" in capsys.readouterr().err
