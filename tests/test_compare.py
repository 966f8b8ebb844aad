"""`drive-r1 score --against`: two prediction files on the same samples, their difference and its paired-bootstrap
interval. Checked by hand where the answer is known, and each resample against `score_predictions` run on the
resampled sample list itself (the published-protocol path, slow and straightforward)."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from test_rewards_helpers import agent, sample

from data.schema import write_jsonl
from data.text import format_trajectory
from drive_r1.cli import main as drive_r1
from rewards.cli import score_predictions
from rewards.compare import compare, contrast, metric_values, resample_counts, sample_scores

GT = [(2.0 * (t + 1), 0.0) for t in range(6)]


def _shift(pts, dy):
    return [(x, y + dy) for x, y in pts]


def _text(pts, think="Meta-action: straight, keep speed."):
    return f"<think>{think}</think>\n{format_trajectory(pts)}"


def _samples(n):
    car = agent("car", 2.0, 1.0, {t: (2.0 * (t + 1) + 0.5, 1.5, 0.0) for t in range(6)})
    return [sample(f"s{i}", future=GT, agents=[car] if i % 3 == 0 else []) for i in range(n)]


def test_a_shift_on_every_sample_is_the_difference_and_the_whole_interval():
    """B is 1 m off on every step of every sample, A is exact: every resample sees +1 m, so the interval is one
    point; the reward's difference is the trajectory term's, exp(-d) by hand."""
    samples = _samples(5)
    a = sample_scores(samples, {s.id: _text(GT) for s in samples})
    b = sample_scores(samples, {s.id: _text(_shift(GT, 1.0)) for s in samples})
    r = compare(a, b, resamples=200)
    for k in ("1s", "2s", "3s", "avg"):
        assert r[f"l2_{k}"] == pytest.approx({"against": 0.0, "predictions": 1.0, "diff": 1.0, "lo": 1.0, "hi": 1.0})
    d = 6 ** 0.5  # stacked distance of six 1 m errors
    t = 2 * np.exp(-d) / (1 + np.exp(-d))
    assert r["reward_trajectory"]["diff"] == pytest.approx(t - 1.0)
    assert r["reward_total"]["diff"] == pytest.approx(t - 1.0)
    assert r["reward_trajectory"]["lo"] == pytest.approx(t - 1.0) and r["reward_format"]["diff"] == 0.0


def test_a_difference_of_two_gaps_by_hand():
    """Four files: model 1 errs 0.2 m with its images and 1.0 m without, model 2 0.5 and 0.6 on every sample, so
    the gaps are 0.8 and 0.1 and their difference 0.7 in every resample. The same contrast of independent draws per
    file would not collapse to a point: the resample weights are shared."""
    samples = _samples(7)
    s = {k: sample_scores(samples, {x.id: _shift(GT, v) for x in samples})
         for k, v in (("m1_img", 0.2), ("m1_blank", 1.0), ("m2_img", 0.5), ("m2_blank", 0.6))}
    r = contrast([(1.0, s["m1_blank"]), (-1.0, s["m1_img"]), (-1.0, s["m2_blank"]), (1.0, s["m2_img"])],
                 resamples=300)["l2_avg"]
    assert r == pytest.approx({"value": 0.7, "lo": 0.7, "hi": 0.7})
    with pytest.raises(ValueError, match="same non-empty set"):
        contrast([(1.0, s["m1_img"]), (-1.0, sample_scores(samples[:3], {x.id: GT for x in samples[:3]}))])


def test_identical_files_differ_by_nothing():
    samples = _samples(6)
    preds = {s.id: _text(_shift(GT, 0.3 * i)) for i, s in enumerate(samples)}
    a = sample_scores(samples, preds)
    r = compare(a, sample_scores(samples, preds), resamples=100)
    assert all(v["diff"] == 0.0 and v["lo"] == 0.0 and v["hi"] == 0.0 for v in r.values() if v["diff"] is not None)


def test_every_resample_equals_scoring_the_resampled_list_itself():
    """The vectorised resamples (count weights, ratios from sums) against `score_predictions` on each resampled
    sample list, with failures (dropped from their steps' denominators) and collisions in both files."""
    rng = np.random.default_rng(3)
    samples = _samples(9)
    preds_a = {s.id: _text(_shift(GT, float(rng.normal()))) for s in samples}
    preds_b = {s.id: _text(_shift(GT, float(rng.normal()))) for s in samples}
    preds_a["s4"] = "no trajectory"
    preds_b["s7"] = "<think>x</think>"
    a, b = sample_scores(samples, preds_a), sample_scores(samples, preds_b)
    counts = resample_counts(len(samples), 25, seed=11)
    va, vb = metric_values(a, counts), metric_values(b, counts)
    for r in range(len(counts)):
        drawn = [s for s, c in zip(samples, counts[r]) for _ in range(int(c))]
        for vals, preds in ((va, preds_a), (vb, preds_b)):
            # the same id drawn twice must be scored twice: give each copy its own id
            copies = [dataclasses.replace(s, id=f"{s.id}#{j}") for j, s in enumerate(drawn)]
            ref = score_predictions(copies, {c.id: preds[s.id] for c, s in zip(copies, drawn)})
            for k in ("1s", "2s", "3s", "avg"):
                assert vals[f"l2_{k}"][r] == pytest.approx(ref["l2"][k], abs=1e-12)
                assert vals[f"collision_{k}"][r] == pytest.approx(ref["collision"][k], abs=1e-12)
            for k, v in ref["rewards"].items():
                assert vals[f"reward_{k}"][r] == pytest.approx(v, abs=1e-12)
    assert np.array_equal(counts.sum(1), np.full(len(counts), len(samples)))


def _scores(offsets):
    """SampleScores of plans that are GT shifted sideways by `offsets` [n] m: L2 is |offset| at every step."""
    samples = [sample(f"p{i}", future=GT) for i in range(len(offsets))]
    return sample_scores(samples, {s.id: _shift(GT, float(o)) for s, o in zip(samples, offsets)})


@pytest.mark.parametrize("level, lo, hi", [(0.95, 0.90, 1.0), (0.5, 0.3, 0.7)])
def test_the_interval_covers_the_true_difference_about_as_often_as_it_says(level, lo, hi):
    """Coverage, on draws from a known population: B's plans are A's moved a further 0.1 m (with noise), so the
    population's L2 Avg difference is E|off_b| - E|off_a|, taken here on 200000 draws. Of 100 draws of 40 samples,
    a 95 % interval must cover it 90 to 100 times and a 50 % one 30 to 70 times: an interval of the wrong width,
    or one not paired (A's spread would widen it), fails one of the two."""
    rng = np.random.default_rng(0)

    def draw(n):
        off_a = rng.normal(0.0, 1.0, n)
        return off_a, off_a + 0.1 + rng.normal(0.0, 0.3, n)

    big_a, big_b = draw(200_000)
    truth = np.abs(big_b).mean() - np.abs(big_a).mean()
    covered = 0
    for seed in range(100):
        off_a, off_b = draw(40)
        r = compare(_scores(off_a), _scores(off_b), resamples=400, seed=seed, level=level)["l2_avg"]
        covered += r["lo"] <= truth <= r["hi"]
    assert lo * 100 <= covered <= hi * 100, covered


def test_score_against_on_the_command_line(tmp_path, capsys):
    samples = _samples(6)
    data = tmp_path / "val.jsonl"
    write_jsonl(data, samples)
    a, b = tmp_path / "a.jsonl", tmp_path / "b.jsonl"
    write_jsonl(a, [{"id": s.id, "text": _text(GT)} for s in samples])
    write_jsonl(b, [{"id": s.id, "text": _text(_shift(GT, 0.5))} for s in samples])
    assert drive_r1(["score", "--data", str(data), "--predictions", str(b), "--against", str(a)]) == 0
    out = capsys.readouterr().out
    assert "| l2_avg | 0.00 | 0.50 | +0.50 | +0.50 to +0.50 | yes |" in out
    assert "| reward_format | 1.0000 | 1.0000 | +0.0000 | +0.0000 to +0.0000 | no |" in out
    assert drive_r1(["score", "--data", str(data), "--predictions", str(b), "--against", str(a), "--json",
                     "--resamples", "50"]) == 0
    r = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert r["l2_avg"]["diff"] == pytest.approx(0.5) and set(r["l2_avg"]) == {"against", "predictions", "diff", "lo",
                                                                               "hi"}


@pytest.mark.parametrize("case, needle", [
    ("other ids", "b.jsonl: none of its 1 prediction ids"),
    ("resamples alone", "--resamples goes with --against"),
    ("zero resamples", "argument --resamples: must be a positive integer, got 0"),
    ("missing file", "b_missing.jsonl"),
])
def test_score_against_bad_input_is_one_line(tmp_path, capsys, case, needle):
    samples = _samples(3)
    data = tmp_path / "val.jsonl"
    write_jsonl(data, samples)
    a = tmp_path / "a.jsonl"
    write_jsonl(a, [{"id": s.id, "text": _text(GT)} for s in samples])
    b = tmp_path / "b.jsonl"
    write_jsonl(b, [{"id": "elsewhere", "text": _text(GT)}] if case == "other ids" else
                [{"id": s.id, "text": _text(GT)} for s in samples])
    argv = {"other ids": ["--predictions", str(a), "--against", str(b)],
            "resamples alone": ["--predictions", str(a), "--resamples", "10"],
            "zero resamples": ["--predictions", str(a), "--against", str(b), "--resamples", "0"],
            "missing file": ["--predictions", str(a), "--against", str(tmp_path / "b_missing.jsonl")]}[case]
    if case in ("resamples alone", "zero resamples"):  # argparse's own: the usage, then one error line
        with pytest.raises(SystemExit) as e:
            drive_r1(["score", "--data", str(data), *argv])
        assert e.value.code == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert err[0].startswith("usage: drive-r1 score") and needle in err[-1], err
        return
    assert drive_r1(["score", "--data", str(data), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and needle in err[0], err
