"""Bad input to `data fast-slow`, `eval`, `eval-qa`, `viz` and `generate`: one error line naming the flag or the
file, exit code 2, checked before any model loads, and nothing written or overwritten. The model loaders are
replaced by ones that fail the test, so a check that comes after them shows up as a failure, not as a slow pass."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import drive_r1.recipes.evaluate as evaluate
import drive_r1.recipes.fastslow as fastslow
import drive_r1.recipes.qa_probe as qa_probe
import vlm.cli
from data.schema import read_samples
from data.text import format_target
from drive_r1 import cli
from vlm.image import MAX_TILES


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    """A synthetic world (4 train, 4 val scenes) and two run directories beside it, each a model/ directory and the
    config.toml of its run: a no-CoT one (target = "none") and a CoT one (target = "mix")."""
    d = tmp_path_factory.mktemp("bad_input")
    assert cli.main(["data", "synth", "--out", str(d), "--train", "4", "--val", "4", "--seed", "3",
                     "--image-size", "56", "--no-progress"]) == 0
    for run, target in (("nocot", "none"), ("cot", "mix")):
        (d / run / "model").mkdir(parents=True)
        (d / run / "config.toml").write_text(f'target = "{target}"\n')
    return d


@pytest.fixture(autouse=True)
def no_model_loads(monkeypatch):
    """Every bad input here must fail before a model loads."""
    def refuse(*_a, **_k):
        raise AssertionError("a model was loaded before the bad input was found")

    for module in (evaluate, fastslow, qa_probe, vlm.cli):
        monkeypatch.setattr(module, "load_pretrained", refuse)


def one_line_error(argv: list[str], capsys, *needles: str) -> str:
    """Run `drive-r1 ARGV` in-process: exit code 2 and one error line containing every needle."""
    assert cli.main(argv) == 2
    lines = [x for x in capsys.readouterr().err.splitlines() if x.strip()]
    assert len(lines) == 1 and lines[0].startswith("drive-r1: error: "), lines
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


def usage_error(argv: list[str], capsys, *needles: str) -> None:
    """An argparse error: exit code 2, the usage, then one error line containing every needle."""
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "error:" in last, last
    for n in needles:
        assert n in last, (n, last)


def snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


# ---- data fast-slow ----

def _fast_slow(world: Path, model: str, data: Path, out: Path, *extra: str) -> list[str]:
    return ["data", "fast-slow", "--model", str(world / model / "model"), "--data", str(data), "--out", str(out),
            *extra]


def test_fast_slow_refuses_to_overwrite_its_input(world, capsys):
    before = snapshot(world)
    train = world / "train.jsonl"
    one_line_error(_fast_slow(world, "nocot", train, train, "--limit", "2"), capsys, "--out", str(train), "--data")
    # the same file by another spelling, and an --out whose difficulty sidecar is the input
    one_line_error(_fast_slow(world, "nocot", train, world / "images" / ".." / "train.jsonl"), capsys, "--data")
    side = world / "stage2.difficulty.json"
    side.write_bytes(train.read_bytes())
    try:
        one_line_error(_fast_slow(world, "nocot", side, world / "stage2.jsonl"), capsys, "sidecar", str(side),
                       "--data")
        assert not (world / "stage2.jsonl").exists()
    finally:
        side.unlink()
    assert snapshot(world) == before


def test_fast_slow_refuses_a_cot_run_before_it_loads(world, tmp_path, capsys):
    one_line_error(_fast_slow(world, "cot", world / "train.jsonl", tmp_path / "s2.jsonl"), capsys,
                   "--model", str(world / "cot" / "model"), "no-CoT")
    assert list(tmp_path.iterdir()) == []


def _answers(monkeypatch, texts):
    """Fast-slow with a model that answers `texts(sample)` (the loader and the generation replaced)."""
    monkeypatch.setattr(fastslow, "load_pretrained", lambda *_a, **_k: (None, None))
    monkeypatch.setattr(fastslow, "generate_predictions",
                        lambda _m, _t, samples, **_k: [{"id": s.id, "text": texts(s)} for s in samples])


def test_fast_slow_refuses_a_model_whose_answers_are_cot(world, tmp_path, monkeypatch, capsys):
    """A CoT model without a config.toml beside it (a released layout): prompted without CoT, it reasons until it
    runs out of tokens, so no answer parses. Refused, and nothing written."""
    model = tmp_path / "released"
    model.mkdir()
    _answers(monkeypatch, lambda s: "<think>Light: none. Pedestrian: none. Lead: none. Lane:")
    out = tmp_path / "out" / "s2.jsonl"
    one_line_error(["data", "fast-slow", "--model", str(model), "--data", str(world / "train.jsonl"), "--out",
                    str(out)], capsys, "--model", str(model), "no-CoT", "4 of 4")
    assert not (tmp_path / "out").exists()


def test_fast_slow_keeps_a_no_cot_models_answers(world, tmp_path, monkeypatch, capsys):
    """The checks let a real no-CoT run through: plans that parse split by the quantile; unparsed plans without a
    CoT (an undertrained no-CoT model) count as hard, with a warning when they are most of them."""
    _answers(monkeypatch, lambda s: format_target(s, "none"))
    out = tmp_path / "s2.jsonl"
    assert cli.main(_fast_slow(world, "nocot", world / "train.jsonl", out)) == 0
    assert len(read_samples(out)) == 4
    split = json.loads(out.with_suffix(".difficulty.json").read_text())
    assert split["parse_failures"] == 0 and "warning" not in capsys.readouterr().err
    _answers(monkeypatch, lambda s: "8. Meta-action: right turn")
    assert cli.main(_fast_slow(world, "nocot", world / "train.jsonl", out)) == 0
    assert "warning: 4 of 4 answers" in capsys.readouterr().err
    assert {s.cot_mode for s in read_samples(out)} == {"long"}


@pytest.mark.parametrize("flag, value, needle", [
    ("--quantile", "2", "--quantile"), ("--quantile", "nan", "--quantile"), ("--quantile", "-0.5", "--quantile"),
    ("--limit", "-20", "--limit"), ("--batch-size", "0", "--batch-size"), ("--batch-size", "-3", "--batch-size"),
])
def test_fast_slow_flag_values_are_checked_first(world, tmp_path, capsys, flag, value, needle):
    usage_error(_fast_slow(world, "nocot", world / "train.jsonl", tmp_path / "s2.jsonl", flag, value), capsys,
                f"argument {needle}", value)
    assert list(tmp_path.iterdir()) == []


def test_fast_slow_checks_out_before_it_generates(world, tmp_path, capsys):
    one_line_error(_fast_slow(world, "nocot", world / "train.jsonl", tmp_path), capsys, "--out", "directory")
    (tmp_path / "afile").write_text("keep")
    one_line_error(_fast_slow(world, "nocot", world / "train.jsonl", tmp_path / "afile" / "s2.jsonl"), capsys,
                   "--out", "afile is a file")
    assert (tmp_path / "afile").read_text() == "keep"


# ---- eval and eval-qa ----

def _eval(world: Path, model: str, *extra: str) -> list[str]:
    return ["eval", "--model", str(world / model / "model"), "--data", str(world / "val.jsonl"), *extra]


@pytest.mark.parametrize("flag, value", [("--limit", "-1"), ("--batch-size", "0"), ("--batch-size", "-1"),
                                         ("--max-new-tokens", "0")])
def test_eval_flag_values(world, tmp_path, capsys, flag, value):
    usage_error(_eval(world, "nocot", "--out", str(tmp_path / "e"), flag, value), capsys, f"argument {flag}", value)
    assert not (tmp_path / "e").exists()


def test_eval_qa_negative_limit(world, tmp_path, capsys):
    usage_error(["eval-qa", "--model", str(world / "nocot" / "model"), "--data", str(world / "val.jsonl"),
                 "--limit", "-1", "--out", str(tmp_path / "qa.json")], capsys, "argument --limit", "-1")
    assert list(tmp_path.iterdir()) == []


def test_eval_given_cot_on_a_no_cot_model_names_the_model(world, tmp_path, capsys):
    msg = one_line_error(_eval(world, "nocot", "--given-cot", "short", "--out", str(tmp_path / "e")), capsys,
                         "--given-cot", "CoT model", str(world / "nocot" / "model"), "no-CoT")
    assert "given_cot must be one of" not in msg
    assert not (tmp_path / "e").exists()


def test_eval_checks_out_before_it_generates(world, tmp_path, capsys):
    afile = tmp_path / "afile"
    afile.write_text("keep")
    one_line_error(_eval(world, "nocot", "--out", str(afile)), capsys, "--out", str(afile), "not a directory")
    one_line_error(_eval(world, "nocot", "--out", str(afile / "sub")), capsys, "--out", "afile is a file")
    assert afile.read_text() == "keep" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


def test_eval_qa_checks_out_and_qa_before_it_loads(world, tmp_path, capsys):
    qa = ["eval-qa", "--model", str(world / "nocot" / "model")]
    one_line_error([*qa, "--data", str(world / "val.jsonl"), "--out", str(tmp_path)], capsys, "--out", "directory")
    rows = [json.loads(x) for x in (world / "val.jsonl").read_text().splitlines()]
    noqa = world / "val_noqa.jsonl"
    noqa.write_text("".join(json.dumps({**r, "qa": []}) + "\n" for r in rows))
    try:
        one_line_error([*qa, "--data", str(noqa)], capsys, str(noqa), "no QA pairs")
    finally:
        noqa.unlink()


# ---- viz ----

def _viz(world: Path, out: Path, *extra: str) -> list[str]:
    return ["viz", "--data", str(world / "val.jsonl"), "--out", str(out), *extra]


def test_viz_negative_n(world, tmp_path, capsys):
    one_line_error(_viz(world, tmp_path / "v", "--n", "-3"), capsys, "--n", "-3")
    assert not (tmp_path / "v").exists()


def test_viz_predictions_that_match_no_sample(world, tmp_path, capsys):
    preds = tmp_path / "preds.jsonl"
    preds.write_text("".join(json.dumps({"id": f"zz{i}", "text": "x"}) + "\n" for i in range(3)))
    one_line_error(_viz(world, tmp_path / "v", "--predictions", str(preds)), capsys, str(preds), "none of its 3")
    assert not (tmp_path / "v").exists()


def _good_metrics(d: Path) -> Path:
    d.mkdir()
    rows = [{"step": s, "reward/total_mean": 1.0 + s / 10, "train/kl": s / 1000} for s in range(1, 5)]
    (d / "metrics.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    return d / "metrics.jsonl"


def test_viz_truncated_metrics_names_file_and_line_and_writes_nothing(world, tmp_path, capsys):
    """What a crashed run leaves: its last line cut. The error names the file and the line; no sample PNG is drawn
    first."""
    good = _good_metrics(tmp_path / "good").read_text()
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "metrics.jsonl").write_text(good + good[:30])
    one_line_error(_viz(world, tmp_path / "v", "--n", "1", "--metrics", str(bad / "metrics.jsonl")), capsys,
                   f"{bad / 'metrics.jsonl'}:5: not valid JSON")
    assert not (tmp_path / "v").exists()
    (bad / "metrics.jsonl").write_text(good)
    (bad / "eval.jsonl").write_text('{"step": 0, "eval/reward_total": 1.0}\n{"step": 2, "eval/rew')
    one_line_error(_viz(world, tmp_path / "v", "--n", "1", "--metrics", str(bad / "metrics.jsonl")), capsys,
                   f"{bad / 'eval.jsonl'}:2: not valid JSON")
    assert not (tmp_path / "v").exists()


@pytest.mark.parametrize("row, needle", [
    ('{"step": "3", "reward/total_mean": 1.0}', "'step' is '3', not a whole number"),
    ('{"step": 3.5, "reward/total_mean": 1.0}', "'step' is 3.5, not a whole number"),
    ('{"step": 5, "reward/total_mean": "high"}', "'reward/total_mean' is 'high', not a number"),
    ('{"step": 5, "train/kl": true}', "'train/kl' is True, not a number"),
])
def test_viz_metrics_value_of_the_wrong_type_names_line_and_key(world, tmp_path, capsys, row, needle):
    """A metrics row whose step or value is not a number is named with its line before anything is drawn (it used
    to reach matplotlib as a traceback); null and NaN stay allowed as gaps in a curve."""
    metrics = _good_metrics(tmp_path / "m")
    metrics.write_text(metrics.read_text() + row + "\n")
    one_line_error(_viz(world, tmp_path / "v", "--n", "1", "--metrics", str(metrics)), capsys, f"{metrics}:5: {needle}")
    assert not (tmp_path / "v").exists()


def test_viz_metrics_null_and_nan_are_gaps_not_errors(tmp_path):
    from drive_r1.viz import read_curves

    metrics = _good_metrics(tmp_path / "m")
    metrics.write_text(metrics.read_text() + '{"step": 5, "reward/total_mean": null, "train/kl": NaN}\n')
    rows, evals, _ = read_curves(metrics)
    assert [r["step"] for r in rows] == [1, 2, 3, 4, 5] and rows[-1]["reward/total_mean"] is None and not evals


# ---- generate ----

@pytest.mark.parametrize("flag, value, needle", [
    ("--max-tiles", "100000", f"1 to {MAX_TILES}"), ("--max-tiles", str(MAX_TILES + 1), f"1 to {MAX_TILES}"),
    ("--temperature", "nan", "finite"), ("--temperature", "inf", "finite"), ("--temperature", "0", "> 0"),
    ("--top-k", "-3", ">= 0"), ("--top-p", "nan", "(0, 1]"),
    ("--seed", "99999999999999999999999", "2**63 - 1"), ("--seed", "-1", "2**63 - 1"),
])
def test_generate_flag_values(tmp_path, capsys, flag, value, needle):
    one_line_error(["generate", "--model", str(tmp_path), "--prompt", "hi", flag, value], capsys, flag, value, needle)


def test_generate_image_directory(tmp_path, capsys):
    one_line_error(["generate", "--model", str(tmp_path), "--prompt", "<image> hi", "--image", str(tmp_path)], capsys,
                   "--image", str(tmp_path), "is a directory")
