"""The paper's steps on nuScenes / DriveLM-format data: the commands of the README's "On nuScenes and DriveLM"
section, in its order, with the cluster preset's configs (configs/internvl2-4b-drivelm/) and their training steps
under torchrun with FSDP (2 gloo ranks), on the nuScenes fixture (tests/test_nuscenes_fixture.py) joined to a DriveLM
file in its published structure (tests/test_drivelm.py). The model is a released-layout InternVL2-4B directory at
micro size (random weights, Phi-3 LM, phi3-chat template); only the sizes (steps, batches, lengths) are overridden."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import torch
from PIL import Image
from safetensors.torch import load_file
from test_drivelm import key_frame, write_drivelm
from test_nuscenes_fixture import VERSION, build
from vlm_testlib import internvl_dir, phi3_llm_config

from data.cot import cot_mode_of, parse_decision
from data.schema import read_samples
from drive_r1.recipes.common import ImageStore, ModelSection, build_or_load, save_run_model, tokenizer_corpus
from vlm import load_pretrained

REPO = Path(__file__).resolve().parent.parent
PRESET = "configs/internvl2-4b-drivelm"


def run(*args: str, ranks: int = 1) -> str:
    launch = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}"] * (ranks > 1)
    proc = subprocess.run([*(launch or [sys.executable]), "-m", "drive_r1.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=300, env={**os.environ, "OMP_NUM_THREADS": "1"})
    # the head of stderr too: under torchrun its tail is the launcher's report, and a rank's own error is above it
    assert proc.returncode == 0, "\n".join([" ".join(args[:2]), proc.stdout[-1500:], proc.stderr[:2500], "[...]",
                                            proc.stderr[-1500:]])
    return proc.stdout + proc.stderr


def released_4b(path: Path, samples) -> Path:
    """A micro InternVL2-4B directory in the released layout, with a tokenizer.json trained on these samples."""
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=512), tokenizer_corpus(samples))
    save_run_model(model, tok, path / "tok", "")
    path.mkdir(exist_ok=True)
    shutil.copy(path / "tok" / "model" / "tokenizer.json", path / "tokenizer.json")
    internvl_dir(path, phi3_llm_config(tok.vocab_size), "phi3-chat")
    return path


def test_nuscenes_and_drivelm_through_stage1_fast_slow_stage2_grpo_and_eval(tmp_path):
    root = build(tmp_path / "nuscenes")
    for k, jpg in enumerate(sorted((root / "samples" / "CAM_FRONT").glob("*.jpg"))):  # the fixture's are one colour
        Image.new("RGB", (64, 36), (40 * k % 255, 90, 160)).save(jpg)
    drivelm = tmp_path / "v1_1_train_nus.json"
    write_drivelm(drivelm, {f"s-A-{k}": key_frame(k) for k in range(8)})
    d, runs = tmp_path / "data", tmp_path / "runs"
    model = lambda name: str(runs / name / "model")  # noqa: E731
    sets = lambda *kv: [x for s in kv for x in ("--set", s)]  # noqa: E731

    run("data", "drivelm", "--json", str(drivelm), "--nuscenes", str(root), "--out", str(d), "--name", "train")
    run("data", "nuscenes", "--dataroot", str(root), "--version", VERSION, "--split", "val", "--out", str(d))
    for split in ("train", "val"):
        run("data", "rp-cot", "--data", str(d / f"{split}.jsonl"), "--out", str(d / "cot" / f"{split}.jsonl"))
    train, val = d / "cot" / "train.jsonl", d / "cot" / "val.jsonl"
    samples = read_samples(train, check_images=True)
    assert len(samples) == 8 and all(s.qa for s in samples)  # DriveLM's QA kept for stage 1
    assert all(cot_mode_of(s.cot["long"]) == "long" and parse_decision(s.cot["short"]) for s in samples)

    small = sets("train.steps=2", "train.progress=false", "train.batch_size=4", "train.micro_batch_size=2",
                 "train.warmup_steps=1", "train.save_every=0")
    init = released_4b(tmp_path / "InternVL2-4B", samples)
    run("train", "sft", "--config", f"{PRESET}/stage1_qa.toml", *sets(f"out={runs / 'stage1'}",
        f"data.train={train}", f"model.init={init}"), *small, ranks=2)
    # InternVL's recipe, as the preset writes it: the ViT frozen, the projector and the LM trained
    before, after = load_file(init / "model.safetensors"), load_file(runs / "stage1" / "model" / "model.safetensors")
    for prefix, moved in (("vision_model.", False), ("mlp1.", True), ("language_model.model.layers.", True)):
        keys = [k for k in before if k.startswith(prefix)]
        assert keys and any(not torch.equal(before[k], after[k]) for k in keys) == moved, prefix
    assert json.loads((runs / "stage1" / "model" / "config.json").read_text())["chat_template"] == "phi3"
    stage1, _ = load_pretrained(runs / "stage1" / "model")
    assert ImageStore.for_model(stage1).tile_counts(samples[0]) == [3]  # CAM_FRONT, 16:9: 2x1 tiles + thumbnail
    run("train", "sft", "--config", f"{PRESET}/nocot.toml", *sets(f"out={runs / 'nocot'}", f"data.train={train}",
        f"model.init={model('stage1')}"), *small, ranks=2)
    run("data", "fast-slow", "--model", model("nocot"), "--data", str(train), "--out", str(d / "stage2.jsonl"),
        "--quantile", "0.5", ranks=2)
    modes = [s.cot_mode for s in read_samples(d / "stage2.jsonl", check_images=True)]
    split = json.loads((d / "stage2.difficulty.json").read_text())
    # two steps of a micro model write no parsable plan, and an unparsed plan counts as hard: all long
    assert (split["n"], split["long"], split["parse_failures"]) == (8, modes.count("long"), 8) and None not in modes
    run("train", "sft", "--config", f"{PRESET}/stage2.toml", *sets(f"out={runs / 'cot_mix'}",
        f"data.train={d / 'stage2.jsonl'}", f"model.init={model('stage1')}"), *small, ranks=2)
    run("train", "grpo", "--config", f"{PRESET}/grpo.toml", *sets(f"out={runs / 'grpo'}", f"data.train={train}",
        f"data.val={val}", f"model.init={model('cot_mix')}", "train.steps=2", "train.progress=false",
        "train.prompts_per_step=2", "train.max_new_tokens=16", "train.warmup_steps=1", "train.eval_every=1",
        "train.save_every=0", "eval_limit=4"), ranks=2)
    run("eval", "--model", model("grpo"), "--data", str(val), "--both", "--out", str(runs / "eval"),
        "--max-new-tokens", "32", ranks=2)

    for name in ("stage1", "nocot", "cot_mix", "grpo"):
        assert (runs / name / "model" / "model.safetensors").is_file(), name
        # InternVL's fine-tune tiling, set once by stage 1 (the fixture's 64x36 images: 2x1 tiles + a thumbnail)
        assert json.loads((runs / name / "model" / "config.json").read_text())["max_tiles"] == 6, name
    grpo = [json.loads(line) for line in (runs / "grpo" / "train" / "metrics.jsonl").read_text().splitlines()]
    assert len(grpo) == 2 and all(r["reward/total_mean"] == r["reward/total_mean"] for r in grpo)
    scores = {p.name: p for p in (runs / "eval").iterdir()}
    assert {"predictions_image.jsonl", "predictions_no_image.jsonl"} <= set(scores), sorted(scores)
    preds = [json.loads(line) for line in (runs / "eval" / "predictions_image.jsonl").read_text().splitlines()]
    assert len(preds) == 6  # every keyframe of the val scene, the masked scene end included


def test_a_preset_without_a_fresh_model_names_model_init(tmp_path):
    import pytest

    from drive_r1.config import ConfigError

    with pytest.raises(ConfigError, match="'model.init': empty, and model.preset is ''"):
        build_or_load(ModelSection(preset=""), ["never read"])
    with pytest.raises(ConfigError, match="'model.train_projector': true needs model.freeze_vision = true"):
        build_or_load(ModelSection(preset="micro", train_projector=True), ["never read"])
    from data.schema import write_jsonl
    from data.world import synth_sample

    write_jsonl(tmp_path / "t.jsonl", [synth_sample(0, "train", 0, cameras=()).sample])
    proc = subprocess.run([sys.executable, "-m", "drive_r1.cli", "train", "sft", "--config", f"{PRESET}/stage2.toml",
                           "--set", f"out={tmp_path / 'o'}", "--set", f"data.train={tmp_path / 't.jsonl'}"], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "set model.init=DIR" in proc.stderr, proc.stderr
