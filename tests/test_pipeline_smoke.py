"""The whole Drive-R1 pipeline at toy size (micro model, a few steps per stage), as `make demo` runs it."""

import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
import torch

REPO = Path(__file__).resolve().parent.parent
SFT_STAGES = ("stage1", "probe", "nocot", "cot_mix", "cot_long", "cot_short")
MODELS = ("nocot", "cot_long", "cot_short", "cot_mix", "grpo")


def _metrics(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]


def _drops(losses: list[float]) -> bool:
    """Finite, and the mean of the last two steps is 0.1 below the mean of the first two. One step's loss is one
    batch's; a micro run's last batch alone can sit above its first (seen: 5.82 ... 5.15, 5.74)."""
    return all(math.isfinite(v) for v in losses) and sum(losses[-2:]) / 2 < sum(losses[:2]) / 2 - 0.1


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory):
    runs = tmp_path_factory.mktemp("demo")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "drive_r1.pipeline", "demo", "--preset", "micro", "--runs",
                           str(runs)], cwd=REPO, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return runs, proc.stdout


def test_every_artefact_exists(demo_run):
    runs, out = demo_run
    for split in ("train", "val"):
        assert (runs / "data" / f"{split}.jsonl").is_file()
    for name in (*SFT_STAGES, "grpo"):
        for f in ("config.json", "model.safetensors", "tokenizer.json"):
            assert (runs / name / "model" / f).is_file(), f"{name}/model/{f}"
        assert (runs / name / "config.toml").is_file()
        assert (runs / name / "train" / "metrics.jsonl").is_file()
    stage2 = [json.loads(line) for line in (runs / "stage2" / "train.jsonl").read_text().splitlines()]
    assert {s["cot_mode"] for s in stage2} <= {"short", "long"} and len(stage2) == 40
    for name in MODELS:
        for v in ("image", "no_image"):
            assert (runs / "eval" / name / f"predictions_{v}.jsonl").is_file()
        scores = json.loads((runs / "eval" / name / "scores.json").read_text())
        assert set(scores) == {"image", "no_image", "gap"} and scores["image"]["n"] == 8
    qa = json.loads((runs / "eval" / "stage1_qa.json").read_text())
    assert qa["n_pairs"] > 0 and math.isfinite(qa["nll_image"]) and math.isfinite(qa["nll_blank"])
    assert 0.0 <= qa["accuracy_image"] <= 1.0 and set(qa["by_domain"]) <= {
        "element recognition", "traffic knowledge", "traffic graph", "target attributes", "ego decision"}
    assert all(0.0 < r["always_mode"] <= 1.0 for r in qa["by_domain"].values())
    assert sum(r["n"] for r in qa["by_question"].values()) == qa["n_pairs"]
    assert all(0.0 <= r["recall_image"] <= 1.0 and 0.0 <= r["recall_blank"] <= 1.0 for r in qa["by_question"].values())
    for name in ("cot_long", "cot_short", "cot_mix", "grpo"):  # every CoT row reports its reasoning accuracy
        r = json.loads((runs / "eval" / name / "scores.json").read_text())["image"]["reasoning"]
        assert r["n"] == 8 and 0.0 <= r["decision"] <= r["cue"] <= 1.0
        f = json.loads((runs / "eval" / name / "scores.json").read_text())["image"]["facts"]
        assert f["n"] == 8 and list(f["by_key"]) == ["Light", "Pedestrian", "Lead", "Lane", "Road"]
        assert all(0.0 <= c["exact"] <= 1.0 and 0.0 < c["always_mode"] <= 1.0 for c in f["by_key"].values())
    results = (runs / "results.md").read_text()
    assert "constant velocity" in results and "fast-and-slow + GRPO" in results
    facts = [line for line in results.splitlines() if line.startswith("| always the most common value |")]
    assert len(facts) == 1 and facts[0].count("|") == 13  # the fact-line table: 12 cells
    diffs = [line for line in results.splitlines() if line.startswith(("| GRPO minus", "| no-CoT SFT: no-image",
                                                                         "| Drive-R1"))]
    cell = re.compile(r"^(–|[+-]\d+\.\d+ \([+-]\d+\.\d+ to [+-]\d+\.\d+\)( \*)?)$")  # a value and its interval
    cells = [c.strip() for line in diffs for c in line.strip("|").split("|")[1:]]
    assert len(diffs) == 5 and len(cells) == 15 and all(cell.match(c) for c in cells), diffs
    assert any(c != "–" for c in cells), diffs  # micro models parse few plans, but their rewards are differences
    fits = [line for line in results.splitlines() if line.startswith(("| history, ego state", "| ... + "))]
    assert len(fits) == 3 and all(math.isfinite(float(line.split(" | ")[4])) for line in fits)  # L2 Avg column
    assert (runs / "pictures" / "grpo_curves.png").stat().st_size > 1000
    assert len(list((runs / "pictures").glob("sample_*.png"))) == 1
    timings = json.loads((runs / "timings.json").read_text())
    assert {"data", "stage1", "probe", "nocot", "fast-slow", "cot_mix", "grpo", "eval grpo"} <= set(timings)
    assert "demo finished" in out


def test_eval_fresh_scores_the_models_on_another_world_seed(demo_run):
    runs = demo_run[0]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "drive_r1.pipeline", "eval-fresh", "--preset", "micro", "--runs",
                           str(runs), "--set", "fresh_val=5"], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    fresh = runs / "fresh"
    meta = json.loads((fresh / "data" / "meta.json").read_text())
    assert meta["seed"] == json.loads((runs / "data" / "meta.json").read_text())["seed"] + 1
    assert meta["counts"] == {"train": 0, "val": 5}
    ids = [json.loads(line)["id"] for line in (fresh / "data" / "val.jsonl").read_text().splitlines()]
    assert ids[0] == f"synth-s{meta['seed']}-val-000000"  # another seed's scenes never share the val's ids
    for name in MODELS:
        assert len((fresh / "eval" / name / "predictions_image.jsonl").read_text().splitlines()) == 5
    results = (fresh / "results.md").read_text()
    assert results.startswith("ST-P3 protocol, 5 val samples") and "| GRPO minus its fast-and-slow start |" in results


@pytest.mark.parametrize("stage", SFT_STAGES)
def test_sft_losses_finite_and_drop(demo_run, stage):
    rows = _metrics(demo_run[0] / stage / "train" / "metrics.jsonl")
    losses = [r["train/loss"] for r in rows]
    assert len(losses) == 6 and _drops(losses), losses


def test_grpo_metrics_finite(demo_run):
    rows = _metrics(demo_run[0] / "grpo" / "train" / "metrics.jsonl")
    assert len(rows) == 6
    for r in rows:
        for k in ("reward/total_mean", "train/loss", "train/kl", "train/grad_norm", "completion/length_mean"):
            assert math.isfinite(r[k]), (k, r[k])
    assert all(r["completion/length_mean"] > 0 for r in rows)
    held_out = _metrics(demo_run[0] / "grpo" / "train" / "eval.jsonl")  # micro: train.eval_every = 3 of 6 steps
    assert [r["step"] for r in held_out] == [0, 3, 6] and all(r["eval/n"] == 8 for r in held_out)
    assert all(math.isfinite(r[k]) for r in held_out
               for k in ("eval/reward_total", "eval/paper_reward_total", "eval/sampled_reward_total"))
    results = (demo_run[0] / "results.md").read_text()
    assert "GRPO held-out check, step | 0 | 3 | 6 |" in results and "| sampled reward (the run's terms" in results


def test_fresh_deletes_only_a_pipeline_run_directory(tmp_path):
    from drive_r1.pipeline import main

    foreign = tmp_path / "mine"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("keep me")
    with pytest.raises(SystemExit) as e:
        main(["data", "--preset", "micro", "--runs", str(foreign), "--fresh"])
    assert "refuses to delete" in str(e.value) and (foreign / "notes.txt").read_text() == "keep me"

    runs = tmp_path / "run"
    main(["data", "--preset", "micro", "--runs", str(runs)])
    stale = runs / "stage1" / "stale.txt"
    stale.parent.mkdir()
    stale.write_text("old")
    main(["data", "--preset", "micro", "--runs", str(runs), "--fresh"])
    assert not stale.exists() and (runs / "data" / "train.jsonl").is_file() and (runs / "timings.json").is_file()


def test_paper_structure_runs_end_to_end(tmp_path):
    # stage2_from = "stage1" (the paper): every planning row starts from stage-1, the no-CoT row is the probe.
    # With vision_pretrain, stage 0 comes first and every later SFT step keeps its ViT.
    import tomllib
    from safetensors.torch import load_file

    runs = tmp_path / "paper"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "drive_r1.pipeline", "demo", "--preset", "micro", "--runs",
                           str(runs), "--set", "stage2_from=stage1", "--set", "vision_pretrain=true"], cwd=REPO,
                          env=env, capture_output=True,
                          text=True, timeout=600)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    assert tomllib.loads((runs / "pipeline.toml").read_text())["stage2_from"] == "stage1"
    assert not (runs / "probe").exists()
    vit = {k: v for k, v in load_file(runs / "stage0" / "model" / "model.safetensors").items()
           if k.startswith(("vision_model.", "mlp1."))}
    fresh = tomllib.loads((runs / "stage0" / "config.toml").read_text())
    assert fresh["stage"] == "vision" and fresh["model"]["init"] == ""
    assert tomllib.loads((runs / "stage1" / "config.toml").read_text())["model"]["init"] == str(runs / "stage0" / "model")
    for name in ("stage1", "nocot", "cot_mix"):  # the stage-0 ViT and projector pass through unchanged
        after = load_file(runs / name / "model" / "model.safetensors")
        assert all(torch.equal(after[k], v) for k, v in vit.items()), name
    stage1 = str(runs / "stage1" / "model")
    for name in ("nocot", "cot_short", "cot_long", "cot_mix"):
        cfg = tomllib.loads((runs / name / "config.toml").read_text())
        assert cfg["model"]["init"] == stage1, name
        losses = [r["train/loss"] for r in _metrics(runs / name / "train" / "metrics.jsonl")]
        assert _drops(losses), (name, losses)
    grpo = tomllib.loads((runs / "grpo" / "config.toml").read_text())
    assert grpo["model"]["init"] == str(runs / "cot_mix" / "model")
    assert len((runs / "stage2" / "train.jsonl").read_text().splitlines()) == 40  # every training scene
    for name in MODELS:
        scores = json.loads((runs / "eval" / name / "scores.json").read_text())
        assert set(scores) == {"image", "no_image", "gap"} and scores["image"]["n"] == 8
    assert "fast-and-slow + GRPO" in (runs / "results.md").read_text()


def test_pipeline_set_rejects_a_bad_key_in_one_line(tmp_path):
    from drive_r1.pipeline import main

    with pytest.raises(SystemExit) as e:
        main(["data", "--preset", "micro", "--runs", str(tmp_path / "r"), "--set", "stage2_frm=stage1"])
    msg = str(e.value)
    assert "unknown key 'stage2_frm'" in msg and "\n" not in msg and not (tmp_path / "r").exists()
