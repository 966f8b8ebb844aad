"""Bad input to the data readers, the converters and `drive-r1 score`: one line naming the file (and the line or the
key), exit code 2, nothing overwritten. And every file the writers rename into place gets the umask's mode."""

from __future__ import annotations

import gzip
import json
import os

import pytest
from test_drivelm import key_frame, write_drivelm
from test_nuscenes_fixture import VERSION, build
from test_rewards_helpers import agent, sample

from data.schema import DataError, atomic_write_text, read_samples, umask_mode, write_jsonl
from drive_r1.cli import main as cli
from rewards.cli import score_predictions
from rewards.parse import parse_output

GT = [[2.0 * (t + 1), 0.0] for t in range(6)]  # test_rewards_helpers.sample's default future
BIG = "1" + "0" * 400  # an int no float can hold


def _fails(capsys, argv: list[str]) -> str:
    """Run `drive-r1 ARGV`, check exit code 2 and a single error line (warnings aside); return that line."""
    assert cli([str(a) for a in argv]) == 2
    err = [line for line in capsys.readouterr().err.splitlines() if not line.startswith("drive-r1: warning: ")]
    assert len(err) == 1 and err[0].startswith("drive-r1: error: "), err
    return err[0]


def _data(tmp_path, ids=("a", "b", "c")):
    path = tmp_path / "val.jsonl"
    write_jsonl(path, [sample(i) for i in ids])
    return path


def _preds(tmp_path, lines, name="pred.jsonl"):
    path = tmp_path / name
    path.write_text("".join((ln if isinstance(ln, str) else json.dumps(ln)) + "\n" for ln in lines))
    return path


# 1. modes


@pytest.mark.parametrize("mask", [0o022, 0o027, 0o002], ids=oct)
def test_written_files_get_the_umask_mode_not_mkstemps_0600(tmp_path, mask):
    old = os.umask(mask)
    umask_mode.cache_clear()
    try:
        atomic_write_text(tmp_path / "a.txt", "x\n")
        write_jsonl(tmp_path / "d.jsonl", [sample("a")])
        syn = tmp_path / "syn"
        assert cli(["data", "synth", "--out", str(syn), "--train", "1", "--val", "0", "--cameras", "BEV",
                    "--image-size", "32", "--no-progress"]) == 0
        files = [tmp_path / "a.txt", tmp_path / "d.jsonl", syn / "train.jsonl", syn / "meta.json",
                 *(syn / "images" / "train").glob("*.png")]
        assert len(files) == 5
        assert {oct(p.stat().st_mode & 0o777) for p in files} == {oct(0o666 & ~mask)}
    finally:
        os.umask(old)
        umask_mode.cache_clear()


# 2. no samples


@pytest.mark.parametrize("text", ["", "\n  \n\t\n"])
def test_a_dataset_without_samples_is_an_error(tmp_path, capsys, text):
    data = tmp_path / "val.jsonl"
    data.write_text(text)
    pred = _preds(tmp_path, [{"id": "a", "trajectory": GT}])
    with pytest.raises(DataError, match="no samples"):
        read_samples(data)
    assert _fails(capsys, ["score", "--data", data, "--predictions", pred]) == f"drive-r1: error: {data}: no samples"
    out = tmp_path / "o.jsonl"
    assert _fails(capsys, ["data", "rp-cot", "--data", data, "--out", out]) == f"drive-r1: error: {data}: no samples"
    assert not out.exists() and data.read_text() == text


# 3. files that are not UTF-8 text, directories


def test_a_file_that_is_not_utf8_names_its_line(tmp_path, capsys):
    data = _data(tmp_path)
    gz = tmp_path / "pred.jsonl.gz"
    gz.write_bytes(gzip.compress(b'{"id": "a", "text": ""}\n'))
    assert _fails(capsys, ["score", "--data", data, "--predictions", gz]) == f"drive-r1: error: {gz}:1: not UTF-8 text"
    later = tmp_path / "later.jsonl"
    later.write_bytes(b'{"id": "a", "text": ""}\n\n{"id": "b", "text": "caf\xe9"}\n')  # Latin-1 on line 3
    assert _fails(capsys, ["score", "--data", data, "--predictions", later]) == \
        f"drive-r1: error: {later}:3: not UTF-8 text"
    with pytest.raises(DataError, match=f"^{gz}:1: not UTF-8 text$"):
        read_samples(gz)


def test_a_directory_is_not_a_file_and_a_missing_path_is_no_such_file(tmp_path, capsys):
    data, pred = _data(tmp_path), _preds(tmp_path, [{"id": "a", "trajectory": GT}])
    d = tmp_path / "preds"
    d.mkdir()
    assert _fails(capsys, ["score", "--data", data, "--predictions", d]) == \
        f"drive-r1: error: {d}: is a directory, not a file"
    assert _fails(capsys, ["score", "--data", d, "--predictions", pred]) == \
        f"drive-r1: error: {d}: is a directory, not a file"
    nope = tmp_path / "nope.jsonl"
    assert _fails(capsys, ["score", "--data", data, "--predictions", nope]) == f"drive-r1: error: {nope}: no such file"


def test_a_device_or_pipe_is_not_a_regular_file(tmp_path, capsys):
    """/dev/null exists, so 'no such file' (what it used to say) was wrong; a FIFO would block a second read."""
    data, pred = _data(tmp_path), _preds(tmp_path, [{"id": "a", "trajectory": GT}])
    fifo = tmp_path / "pred.fifo"
    os.mkfifo(fifo)
    for odd in ("/dev/null", fifo):
        assert _fails(capsys, ["score", "--data", data, "--predictions", odd]) == \
            f"drive-r1: error: {odd}: not a regular file (a device, pipe or socket)"
    assert _fails(capsys, ["score", "--data", "/dev/null", "--predictions", pred]) == \
        "drive-r1: error: /dev/null: not a regular file (a device, pipe or socket)"


@pytest.mark.parametrize("case", ["table_not_utf8", "table_dir", "scenes_dir", "scenes_not_utf8", "can_dir"])
def test_nuscenes_files_that_are_not_text_files(tmp_path, capsys, case):
    root = build(tmp_path / "nusc")
    out = tmp_path / "out"
    argv = ["data", "nuscenes", "--dataroot", root, "--version", VERSION, "--split", "train", "--out", out]
    scenes = tmp_path / "scenes.txt"
    if case == "table_not_utf8":
        bad = root / VERSION / "scene.json"
        bad.write_bytes(gzip.compress(bad.read_bytes()))
        expect = f"{bad}:1: not UTF-8 text"
    elif case in ("table_dir", "can_dir"):
        bad = root / VERSION / "category.json" if case == "table_dir" else root / "can_bus" / "scene-0061_pose.json"
        bad.unlink()
        bad.mkdir()
        expect = f"{bad}: is a directory, not a file"
    elif case == "scenes_dir":
        scenes.mkdir()
        argv += ["--scenes", scenes]
        expect = f"{scenes}: is a directory, not a file"
    else:
        scenes.write_bytes(b"scene-0061\n# caf\xe9\n")
        argv += ["--scenes", scenes]
        expect = f"{scenes}:2: not UTF-8 text"
    assert _fails(capsys, argv) == f"drive-r1: error: {expect}"
    assert not (out / "train.jsonl").exists()


@pytest.mark.parametrize("case", ["dir", "not_utf8"])
def test_drivelm_json_that_is_not_a_text_file(tmp_path, capsys, case):
    root = build(tmp_path / "nuscenes")
    js = tmp_path / "v1_1_val_nus.json"
    if case == "dir":
        js.mkdir()
        expect = f"{js}: is a directory, not a file"
    else:
        write_drivelm(js, {"s-A-4": key_frame(4)})
        js.write_bytes(b"\x89PNG\r\n" + js.read_bytes())
        expect = f"{js}:1: not UTF-8 text"
    out = tmp_path / "out"
    assert _fails(capsys, ["data", "drivelm", "--json", js, "--nuscenes", root, "--out", out]) == \
        f"drive-r1: error: {expect}"
    assert not out.exists()


def test_json_the_decoder_refuses_is_bad_json_on_its_line(tmp_path, capsys):
    data = _data(tmp_path)
    digits = _preds(tmp_path, [{"id": "a", "trajectory": GT}, '{"id": "b", "trajectory": [[' + "1" * 5000 + ", 0]]}"])
    assert _fails(capsys, ["score", "--data", data, "--predictions", digits]) == (
        f"drive-r1: error: {digits}:2: not valid JSON (Exceeds the limit (4300 digits) for integer string conversion)")
    deep = _preds(tmp_path, ["[" * 100_000], "deep.jsonl")
    assert _fails(capsys, ["score", "--data", data, "--predictions", deep]) == \
        f"drive-r1: error: {deep}:1: not valid JSON (nested too deeply)"


# 4. prediction ids


def test_score_refuses_predictions_whose_ids_are_not_the_datas(tmp_path, capsys):
    data = _data(tmp_path)
    before = data.read_bytes()
    other = _preds(tmp_path, [{"id": "x", "trajectory": GT}, {"id": "y", "trajectory": GT}])
    assert _fails(capsys, ["score", "--data", data, "--predictions", other]) == (
        f"drive-r1: error: {other}: none of its 2 prediction ids is a sample id of {data} (first: 'x'); "
        "predictions of another split?")
    mixed = _preds(tmp_path, [{"id": "a", "trajectory": GT}, {"id": "zzz", "trajectory": GT},
                              {"id": "b", "trajectory": GT}])
    assert _fails(capsys, ["score", "--data", data, "--predictions", mixed]) == (
        f"drive-r1: error: {mixed}: 1 of its 3 predictions has an id that is not a sample id of {data} "
        "(first: 'zzz')")
    for text in ("", "\n\n"):
        empty = tmp_path / "empty.jsonl"
        empty.write_text(text)
        assert _fails(capsys, ["score", "--data", data, "--predictions", empty]) == \
            f"drive-r1: error: {empty}: no predictions"
    assert data.read_bytes() == before


def test_missing_predictions_still_count_as_failures(tmp_path, capsys):
    data = _data(tmp_path)
    pred = _preds(tmp_path, [{"id": "a", "trajectory": GT}, {"id": "a", "trajectory": GT}])
    assert cli(["score", "--data", str(data), "--predictions", str(pred), "--json"]) == 0
    out, err = capsys.readouterr()
    assert json.loads(out.splitlines()[-1])["parse_failures"] == 2  # b and c
    assert "ids: matched 1, unknown 0, duplicate 1, missing 2" in err


# 5. numbers no float holds


def test_a_huge_integer_is_an_error_in_a_json_field_and_a_parse_failure_in_text(tmp_path, capsys):
    data = _data(tmp_path, ids=("a",))
    pred = _preds(tmp_path, ['{"id": "a", "trajectory": [[' + BIG + ", 0], [1, 2], [3, 4], [5, 6], [7, 8], [9, 0]]}"])
    assert _fails(capsys, ["score", "--data", data, "--predictions", pred]) == (
        f"drive-r1: error: {pred}:1: field 'trajectory': expected 6 [x, y] finite numbers, got an integer too "
        "large for a float")
    text = "<trajectory>[(" + BIG + ", 0.00)" + ", (1.00, 0.00)" * 5 + "]</trajectory>"
    assert parse_output(text).status == "non_finite"
    pred = _preds(tmp_path, [{"id": "a", "text": text}])
    assert cli(["score", "--data", str(data), "--predictions", str(pred), "--json"]) == 0
    assert json.loads(capsys.readouterr().out.splitlines()[-1])["parse_failures"] == 1
    assert score_predictions(read_samples(data), {"a": [[10**400, 0]] + [[0, 0]] * 5})["parse_failures"] == 1


@pytest.mark.parametrize("edit, field", [
    (lambda r: r["future"][2].__setitem__(0, 10**400), "future[2]"),
    (lambda r: r["ego_status"].__setitem__("speed", 10**400), "ego_status.speed"),
    (lambda r: r["agents"][0]["pose"].__setitem__(1, -(10**400)), "agents[0].pose[0]"),  # [0]: the one pose
])
def test_a_huge_integer_in_a_dataset_is_a_field_error(tmp_path, edit, field):
    rec = json.loads(json.dumps(sample("a", agents=[agent("car", 4.5, 1.9, {0: (10.0, 0.0, 0.0)})]).to_json()))
    edit(rec)
    path = tmp_path / "val.jsonl"
    path.write_text(json.dumps(rec) + "\n")
    with pytest.raises(DataError) as e:
        read_samples(path)
    assert str(e.value) == f"{path}:1: field '{field}': expected a finite number, got an integer too large for a float"


# 6. DriveLM --name


def _drivelm(tmp_path):
    root = build(tmp_path / "nuscenes")
    js = tmp_path / "v1_1_val_nus.json"
    write_drivelm(js, {"s-A-4": key_frame(4)})
    return root, js


@pytest.mark.parametrize("name", ["../../escaped", "sub/x", ".", "..", ""])
def test_drivelm_name_must_be_a_plain_file_stem(tmp_path, capsys, name):
    root, js = _drivelm(tmp_path)
    out = tmp_path / "a" / "b" / "out"
    argv = ["data", "drivelm", "--json", js, "--nuscenes", root, "--out", out]
    assert _fails(capsys, argv + ["--name", name]) == (
        f"drive-r1: error: --name {name!r}: expected a file stem, not a path (no '/', not empty, '.' or '..')")
    assert not list(tmp_path.rglob("*.jsonl")) and not list(tmp_path.rglob("*.meta.json"))
    assert cli([str(a) for a in argv + ["--name", "ok"]]) == 0  # the same run with a plain stem works
    assert sorted(p.name for p in out.iterdir()) == ["ok.jsonl", "ok.meta.json"]


def test_drivelm_never_writes_over_its_json(tmp_path, capsys):
    root, js = _drivelm(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    inside = out / "v.meta.json"
    inside.write_bytes(js.read_bytes())
    before = inside.read_bytes()
    assert _fails(capsys, ["data", "drivelm", "--json", inside, "--nuscenes", root, "--out", out, "--name", "v"]) == (
        f"drive-r1: error: {inside}: would overwrite --json {inside} (the input is never overwritten); choose "
        "another --name or --out")
    assert inside.read_bytes() == before and not (out / "v.jsonl").exists()


# 7. rp-cot's side file


@pytest.mark.parametrize("out_name", ["z.jsonl", "z"])
def test_rpcot_side_file_never_replaces_the_input(tmp_path, capsys, out_name):
    src = tmp_path / "z.meta.json"
    write_jsonl(src, [sample("a")])
    before = src.read_bytes()
    out = tmp_path / out_name
    assert _fails(capsys, ["data", "rp-cot", "--data", src, "--out", out]) == (
        f"drive-r1: error: {src}: the side file of --out {out} would overwrite --data (the input is never "
        "overwritten); choose another --out")
    assert src.read_bytes() == before and not out.exists()


def test_rpcot_help_names_the_side_file_the_code_writes(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        cli(["data", "rp-cot", "--help"])
    assert e.value.code == 0
    help_text = " ".join(capsys.readouterr().out.split())
    assert "OUT with its last suffix replaced by .meta.json (--out cot/train.jsonl writes cot/train.meta.json)" in \
        help_text
    src = tmp_path / "in.jsonl"
    write_jsonl(src, [sample("a")])
    out = tmp_path / "cot" / "train.jsonl"
    assert cli(["data", "rp-cot", "--data", str(src), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.parent.iterdir()) == ["train.jsonl", "train.meta.json"]


# 8. nuScenes fields read as strings, flags and sizes; duplicate tokens


def _break(root, table, edit):
    path = root / VERSION / f"{table}.json"
    rows = json.loads(path.read_text())
    edit(rows)
    path.write_text(json.dumps(rows))
    return path


@pytest.mark.parametrize("table, edit, expect", [
    ("category", lambda rows: rows[0].update(name=None),
     "record 'cat-vehicle.car': field 'name': expected a string, got None"),
    ("scene", lambda rows: rows[0].update(name=["x"]), "record 'scene-A': field 'name': expected a string, got ['x']"),
    ("sensor", lambda rows: rows[0].update(channel=None),
     "record 'sensor-LIDAR_TOP': field 'channel': expected a string, got None"),
    ("sample_data", lambda rows: rows[0].update(is_key_frame="yes"),
     "record 'sd-s-A-0-LIDAR_TOP': field 'is_key_frame': expected true or false, got 'yes'"),
    ("sample_data", lambda rows: rows[1].update(filename="/etc/hostname"),
     "record 'sd-s-A-0-CAM_FRONT': field 'filename': expected a path inside the dataroot, got '/etc/hostname'"),
    ("sample_data", lambda rows: rows[1].update(filename="samples/../../outside.jpg"),
     "record 'sd-s-A-0-CAM_FRONT': field 'filename': expected a path inside the dataroot, got "
     "'samples/../../outside.jpg'"),
    ("sample_annotation", lambda rows: rows[0].update(instance_token=["inst-car"]),
     "record 'ann-inst-car-4': field 'instance_token': expected a string, got ['inst-car']"),
    ("sample", lambda rows: rows.append(dict(rows[0])), "record 15: duplicate token 's-A-0' (a token names one record)"),
    ("sample_annotation", lambda rows: rows[0].update(size=[0, 4.5, 1.6]),
     "record 'ann-inst-car-4': field 'size': expected a width and length > 0 m, got [0.0, 4.5, 1.6]"),
])
def test_nuscenes_bad_records_are_one_line_naming_the_table_and_record(tmp_path, capsys, table, edit, expect):
    root = build(tmp_path / "nusc")
    path = _break(root, table, edit)
    out = tmp_path / "out"
    argv = ["data", "nuscenes", "--dataroot", root, "--version", VERSION, "--split", "train", "--out", out]
    assert _fails(capsys, argv) == f"drive-r1: error: {path}: {expect}"
    assert not (out / "train.jsonl").exists()


# 9. agent sizes


@pytest.mark.parametrize("size", [[-4, -2], [4.5, 0], [0.0, 1.9]])
def test_agent_size_must_be_positive(tmp_path, capsys, size):
    rec = json.loads(json.dumps(sample("a", agents=[agent("car", 4.5, 1.9, {0: (10.0, 0.0, 0.0)})]).to_json()))
    rec["agents"][0]["size"] = size
    data = tmp_path / "val.jsonl"
    data.write_text(json.dumps(rec) + "\n")
    expect = f"{data}:1: field 'agents[0].size': expected [length, width] > 0 metres, got {size!r}"
    with pytest.raises(DataError) as e:
        read_samples(data)
    assert str(e.value) == expect
    pred = _preds(tmp_path, [{"id": "a", "trajectory": GT}])
    assert _fails(capsys, ["score", "--data", data, "--predictions", pred]) == f"drive-r1: error: {expect}"


def test_nuscenes_with_no_scenes_writes_nothing_and_says_so(tmp_path, capsys):
    root = build(tmp_path / "nusc")
    (root / VERSION / "scene.json").write_text("[]")
    out = tmp_path / "out"
    line = _fails(capsys, ["data", "nuscenes", "--dataroot", root, "--version", VERSION, "--split", "train",
                           "--out", out])
    assert str(root) in line and "no key frames in the 0 scenes" in line, line
    assert not (out / "train.jsonl").exists()
