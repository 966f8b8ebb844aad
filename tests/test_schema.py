"""PlanningSample JSONL: round trip, and bad input that fails with one line naming the file, line and field."""

import json

import pytest

from data.schema import DataError, read_samples, sample_from_json, write_jsonl
from data.world import synth_sample
from drive_r1.cli import main as cli_main


@pytest.fixture(scope="module")
def records():
    return [synth_sample(2, "val", i, cameras=()).sample for i in range(5)]


def _write_lines(tmp_path, lines):
    p = tmp_path / "bad.jsonl"
    p.write_text("".join(line + "\n" for line in lines))
    return p


def test_round_trip_is_exact(tmp_path, records):
    path = tmp_path / "d" / "val.jsonl"
    assert write_jsonl(path, records) == 5
    back = read_samples(path)
    assert [b.to_json() for b in back] == [r.to_json() for r in records]
    assert back[0].root == str(path.parent)
    assert not list(path.parent.glob(".*.tmp"))  # the temp file was renamed away
    again = tmp_path / "again.jsonl"
    write_jsonl(again, back)
    assert again.read_bytes() == path.read_bytes()


def _good(records) -> dict:
    return json.loads(json.dumps(records[0].to_json()))


def _one_line_error(path, check_images=False) -> str:
    with pytest.raises(DataError) as e:
        read_samples(path, check_images=check_images)
    msg = str(e.value)
    assert "\n" not in msg
    return msg


def test_truncated_line(tmp_path, records):
    good = json.dumps(_good(records))
    p = _write_lines(tmp_path, [good, good[: len(good) // 2]])
    msg = _one_line_error(p)
    assert msg.startswith(f"{p}:2: ") and "not valid JSON" in msg


def test_missing_field(tmp_path, records):
    rec = _good(records)
    del rec["ego_status"]["yaw_rate"]
    p = _write_lines(tmp_path, [json.dumps(_good(records)), json.dumps(_good(records)), json.dumps(rec)])
    assert _one_line_error(p) == f"{p}:3: field 'ego_status.yaw_rate': missing"
    rec = _good(records)
    del rec["agents"][1]["size"]
    p = _write_lines(tmp_path, [json.dumps(rec)])
    assert _one_line_error(p) == f"{p}:1: field 'agents[1].size': missing"
    rec = _good(records)
    del rec["future"]
    p = _write_lines(tmp_path, [json.dumps(rec)])
    assert _one_line_error(p) == f"{p}:1: field 'future': missing"


def test_wrong_length_trajectory(tmp_path, records):
    rec = _good(records)
    rec["future"] = rec["future"][:5]
    p = _write_lines(tmp_path, [json.dumps(rec)])
    assert _one_line_error(p) == f"{p}:1: field 'future': expected 6 points, got 5"
    rec = _good(records)
    rec["ego_history"][1] = [1.0]
    p = _write_lines(tmp_path, [json.dumps(rec)])
    assert _one_line_error(p).startswith(f"{p}:1: field 'ego_history[1]': expected 2 numbers")


def test_bad_values(tmp_path, records):
    for key, value, field in [("command", "UP", "command"), ("future_mask", [1, 1, 1, 1, 1, 2], "future_mask")]:
        rec = _good(records)
        rec[key] = value
        p = _write_lines(tmp_path, [json.dumps(rec)])
        assert _one_line_error(p).startswith(f"{p}:1: field '{field}':")
    rec = _good(records)
    rec["agents"][0]["future"] = rec["agents"][0]["future"][:3]
    with pytest.raises(DataError, match=r"x:7: field 'agents\[0\].future': expected 6 entries"):
        sample_from_json(rec, "x:7")


def test_missing_image(tmp_path, records):
    rec = _good(records)
    rec["images"] = [{"camera": "CAM_FRONT", "path": "images/nope.png"}]
    p = _write_lines(tmp_path, [json.dumps(rec)])
    read_samples(p)  # paths are only checked when asked
    msg = _one_line_error(p, check_images=True)
    assert msg.startswith(f"{p}:1: field 'images[0].path': image file ") and "nope.png does not exist" in msg


def test_duplicate_ids_and_missing_file(tmp_path, records):
    good = json.dumps(_good(records))
    p = _write_lines(tmp_path, [good, good])
    assert "duplicate sample id" in _one_line_error(p)
    assert _one_line_error(tmp_path / "absent.jsonl").endswith("absent.jsonl: no such file")


@pytest.mark.parametrize("argv,needle", [
    (["--train", "-1"], "--train must be >= 0, got -1"),
    (["--val", "0", "--train", "0"], "nothing to write"),
    (["--cameras", "CAM_BACK"], "--cameras 'CAM_BACK'"),
    (["--image-size", "8"], "--image-size must be in [32, 1024], got 8"),
])
def test_synth_cli_rejects_bad_arguments(tmp_path, capsys, argv, needle):
    rc = cli_main(["data", "synth", "--out", str(tmp_path / "o"), *argv])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and err.startswith("drive-r1: error: ") and needle in err and "\n" not in err
    assert not (tmp_path / "o" / "train.jsonl").exists()


def test_an_image_that_is_not_one_is_named_with_its_line(tmp_path, records):
    from PIL import Image

    rec = _good(records)
    (tmp_path / "images").mkdir(exist_ok=True)
    Image.new("RGB", (8, 8)).save(tmp_path / "images" / "ok.png")
    (tmp_path / "images" / "bad.png").write_bytes(b"not a png at all")
    good = {**rec, "id": "a", "images": [{"camera": "CAM_FRONT", "path": "images/ok.png"}]}
    bad = {**rec, "id": "b", "images": [{"camera": "CAM_FRONT", "path": "images/ok.png"},
                                        {"camera": "CAM_BACK", "path": "images/bad.png"}]}
    p = _write_lines(tmp_path, [json.dumps(good), json.dumps(bad)])
    msg = _one_line_error(p, check_images=True)
    assert msg.startswith(f"{p}:2: field 'images[1].path': image file ") and "bad.png cannot be read" in msg, msg
    assert len(read_samples(p)) == 2  # not opened unless asked
