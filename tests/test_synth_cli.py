"""`drive-r1 data synth`: byte-identical re-runs, readable output, meta.json, camera and size flags."""

import io
import json

from PIL import Image

from data.cli import main_synth
from data.schema import read_samples
from data.world import GENERATOR_VERSION, synth_sample


def _files(root):
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_two_runs_are_byte_identical_and_readable(tmp_path):
    argv = ["--train", "12", "--val", "6", "--seed", "4", "--no-progress"]
    assert main_synth(["--out", str(tmp_path / "a"), *argv]) == 0
    assert main_synth(["--out", str(tmp_path / "b"), *argv]) == 0
    a, b = _files(tmp_path / "a"), _files(tmp_path / "b")
    assert a == b and len(a) == 3 + 18 * 2  # two JSONL, meta.json, two PNGs per sample
    assert not any(name.endswith(".tmp") for name in a)
    train = read_samples(tmp_path / "a" / "train.jsonl", check_images=True)
    val = read_samples(tmp_path / "a" / "val.jsonl", check_images=True)
    assert len(train) == 12 and len(val) == 6
    assert {s.id for s in train}.isdisjoint({s.id for s in val})
    # a sample does not depend on how many others were generated
    assert val[3].to_json() == synth_sample(4, "val", 3, cameras=("CAM_FRONT", "BEV")).sample.to_json()
    meta = json.loads(a["meta.json"])
    assert meta["version"] == GENERATOR_VERSION and meta["seed"] == 4
    assert meta["counts"] == {"train": 12, "val": 6} and meta["cameras"] == ["CAM_FRONT", "BEV"]
    st = meta["splits"]["val"]
    assert st["count"] == 6 and abs(sum(st["cues"].values()) - 1) < 1e-3
    assert set(st["cv_l2"]) == {"1s", "2s", "3s", "avg"} and st["cv_l2"]["3s"] >= st["cv_l2"]["1s"]


def test_other_seed_differs(tmp_path):
    main_synth(["--out", str(tmp_path / "a"), "--train", "3", "--val", "0", "--seed", "1", "--no-progress"])
    main_synth(["--out", str(tmp_path / "b"), "--train", "3", "--val", "0", "--seed", "2", "--no-progress"])
    assert (tmp_path / "a" / "train.jsonl").read_bytes() != (tmp_path / "b" / "train.jsonl").read_bytes()


def test_camera_and_size_flags(tmp_path):
    out = tmp_path / "o"
    assert main_synth(["--out", str(out), "--train", "2", "--val", "1", "--image-size", "64", "--cameras", "BEV",
                       "--no-progress"]) == 0
    samples = read_samples(out / "train.jsonl", check_images=True)
    assert [im["camera"] for im in samples[0].images] == ["BEV"]
    img = Image.open(io.BytesIO(samples[0].image_paths()[0].read_bytes()))
    assert img.size == (64, 64) and img.mode == "RGB"
    assert not list((out / "images" / "train").glob("*CAM_FRONT*"))
    assert json.loads((out / "meta.json").read_text())["image_size"] == 64
