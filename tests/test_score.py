"""`drive-r1 score` end to end and `score_predictions`: table, JSON keys, id accounting and bad files."""

from __future__ import annotations

import json
import math

import pytest
from test_rewards_helpers import agent, sample

from data.schema import write_jsonl
from data.text import format_trajectory
from drive_r1.cli import main as drive_r1
from rewards import RewardConfig
from rewards.cli import read_predictions, score_predictions

GT = [(2.0 * (t + 1), 0.0) for t in range(6)]
OFF = [(x, y + 1.0) for x, y in GT]  # 1 m to the left at every step: L2 = 1 everywhere


def _samples():
    # y in [1, 2]: cells (columns 102..104) and metres overlap OFF's box (y 0.075..1.925, columns 100..103) but not
    # GT's (y -0.925..0.925, columns 98..101), so every step of 'c' is a counted collision.
    car = agent("car", 2.0, 1.0, {t: (2.0 * (t + 1) + 0.5, 1.5, 0.0) for t in range(6)})
    return [sample("a", future=GT), sample("b", future=GT), sample("c", future=GT, agents=[car])]


def _text(pts, think="Meta-action: straight, keep speed."):
    return f"<think>{think}</think>\n{format_trajectory(pts)}"


def test_score_predictions_by_hand():
    preds = {"a": _text(GT), "b": "garbage", "c": _text(OFF)}
    r = score_predictions(_samples(), preds)
    assert set(r) == {"protocol", "n", "parse_failures", "l2", "collision", "rewards"}
    assert (r["protocol"], r["n"], r["parse_failures"]) == ("stp3", 3, 1)
    # Counted: a (L2 0) and c (L2 1) -> 0.5 at every step; c collides at every step, a never.
    assert r["l2"] == pytest.approx({"1s": 0.5, "2s": 0.5, "3s": 0.5, "avg": 0.5})
    assert r["collision"] == pytest.approx({"1s": 50.0, "2s": 50.0, "3s": 50.0, "avg": 50.0})
    # Rewards average over all 3 samples; the failure scores 0 everywhere. c: d = sqrt(6 * 1^2).
    d = math.sqrt(6.0)
    assert r["rewards"]["trajectory"] == pytest.approx((1.0 + 0.0 + 2 * math.exp(-d) / (1 + math.exp(-d))) / 3)
    assert r["rewards"]["format"] == pytest.approx(2 / 3)
    assert r["rewards"]["meta_action"] == pytest.approx(2 / 3)
    assert r["rewards"]["repetition"] == 0.0
    total = sum(r["rewards"][k] for k in ("trajectory", "format", "repetition", "meta_action"))
    assert r["rewards"]["total"] == pytest.approx(total)
    assert set(r["rewards"]) == {"trajectory", "format", "repetition", "meta_action", "total"}
    with_c = score_predictions(_samples(), preds, reward_config=RewardConfig(collision=True))["rewards"]
    assert with_c["collision"] == pytest.approx(-1 / 3)  # c hits its car at every step; a and the failure do not
    assert with_c["total"] == pytest.approx(total - 1 / 3)
    pts = score_predictions(_samples(), [("a", GT), ("c", OFF)], protocol="uniad", collision="polygon")
    assert pts["parse_failures"] == 1 and set(pts["rewards"]) == {"trajectory"}  # 'b' missing
    assert pts["collision"]["3s"] == pytest.approx(50.0)


def _write(tmp_path, lines):
    data = tmp_path / "val.jsonl"
    write_jsonl(data, _samples())
    pred = tmp_path / "pred.jsonl"
    pred.write_text("".join((line if isinstance(line, str) else json.dumps(line)) + "\n" for line in lines))
    return str(data), str(pred)


def test_cli_json_and_id_report(tmp_path, capsys):
    data, pred = _write(tmp_path, [
        {"id": "a", "text": _text(GT)},
        {"id": "a", "text": "a second line for a is ignored"},
        {"id": "c", "trajectory": [list(p) for p in OFF]},
    ])
    assert drive_r1(["score", "--data", data, "--predictions", pred, "--json"]) == 0
    out, err = capsys.readouterr()
    result = json.loads(out.strip().splitlines()[-1])
    assert set(result) == {"protocol", "n", "parse_failures", "l2", "collision", "rewards"}
    assert result["parse_failures"] == 1  # 'b' is missing
    assert "matched 2, unknown 0, duplicate 1, missing 1" in err  # an unknown id is an error: test_bad_input_data
    assert drive_r1(["score", "--data", data, "--predictions", pred, "--protocol", "uniad"]) == 0
    out, _ = capsys.readouterr()
    lines = out.splitlines()
    assert lines[1].startswith("| protocol | L2 1s (m)") and lines[3].startswith("| uniad (grid) | 0.50 | 0.50 | 0.50 |")
    assert "parse failures = 1 (33.33%)" in out


@pytest.mark.parametrize(
    "line,message",
    [
        ("{not json", "pred.jsonl:2: not valid JSON"),
        ("[1, 2]", "pred.jsonl:2: expected a JSON object"),
        ('{"text": "x"}', "pred.jsonl:2: field 'id'"),
        ('{"id": "b"}', "pred.jsonl:2: expected exactly one of 'text' or 'trajectory'"),
        ('{"id": "b", "text": 3}', "pred.jsonl:2: field 'text'"),
        ('{"id": "b", "trajectory": [[1, 2]]}', "pred.jsonl:2: field 'trajectory'"),
        ('{"id": "b", "trajectory": [[1, NaN], [0, 0], [0, 0], [0, 0], [0, 0], [0, 0]]}', "field 'trajectory'"),
    ],
)
def test_bad_prediction_file_is_one_line_error(tmp_path, capsys, line, message):
    data, pred = _write(tmp_path, [{"id": "a", "text": _text(GT)}, line])
    assert drive_r1(["score", "--data", data, "--predictions", pred]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and message in err
    with pytest.raises(ValueError, match="pred.jsonl:2"):
        read_predictions(pred)


def test_bad_data_file_and_missing_file(tmp_path, capsys):
    data, pred = _write(tmp_path, [{"id": "a", "text": _text(GT)}])
    assert drive_r1(["score", "--data", data, "--predictions", str(tmp_path / "nope.jsonl")]) == 2
    assert "nope.jsonl: no such file" in capsys.readouterr().err
    with open(data, "a") as f:
        f.write('{"id": "broken"}\n')
    assert drive_r1(["score", "--data", data, "--predictions", pred]) == 2
    assert "val.jsonl:4" in capsys.readouterr().err


def test_library_inputs_dicts_and_arrays():
    import numpy as np

    samples = _samples()
    as_dicts = [{"id": "a", "text": _text(GT)}, {"id": "c", "trajectory": OFF}]
    assert score_predictions(samples, as_dicts)["parse_failures"] == 1
    arrays = {"a": np.array(GT), "b": np.full((6, 2), np.nan), "c": np.array(OFF) * 1e4}
    r = score_predictions(samples, arrays)
    assert r["parse_failures"] == 2 and r["l2"]["avg"] == 0.0  # NaN and 20 km away fail; 'a' is exact
    with pytest.raises(ValueError, match="prediction for 'a': expected 6"):
        score_predictions(samples, {"a": np.zeros((5, 2))})


def test_no_think_scores_a_no_cot_answer_as_eval_does(tmp_path, capsys):
    """A no-CoT model writes the trajectory alone: its format reward is 0 under the default (a <think> block is
    required) and 1 with --no-think, which wants the trajectory alone, as `drive-r1 eval` scores a no-CoT model
    (RewardConfig(require_think=False))."""
    data, pred = _write(tmp_path, [{"id": s, "text": format_trajectory(GT)} for s in "abc"])
    cot = tmp_path / "cot.jsonl"
    cot.write_text("".join(json.dumps({"id": s, "text": _text(GT)}) + "\n" for s in "abc"))
    formats = {}
    for extra in ([], ["--no-think"]):
        assert drive_r1(["score", "--data", data, "--predictions", pred, "--json", *extra]) == 0
        formats[bool(extra)] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["rewards"]["format"]
    assert formats == {False: 0.0, True: 1.0}
    assert score_predictions(_samples(), {s: format_trajectory(GT) for s in "abc"},
                             reward_config=RewardConfig(require_think=False))["rewards"]["format"] == 1.0
    # --against scores both files alike: by default the CoT file's format is 1 and the no-CoT file's 0; with
    # --no-think the other way round (the format then wants the trajectory alone)
    diffs = {}
    for extra in ([], ["--no-think"]):
        assert drive_r1(["score", "--data", data, "--predictions", str(cot), "--against", pred, "--json",
                         "--resamples", "50", *extra]) == 0
        diffs[bool(extra)] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])["reward_format"]
    assert [(d["predictions"], d["against"], d["diff"]) for d in (diffs[False], diffs[True])] == [
        (1.0, 0.0, 1.0), (0.0, 1.0, -1.0)]
