"""Bad input to the engine and the checkpoints: a one-line error naming the key or the file, exit code 2, and no
traceback. Out-of-range training keys; a device that is not there; a model directory whose weights or config are
broken (what an interrupted copy leaves); a resume from a checkpoint that is cut short or is another model's; a
metrics file cut short by a killed run. And the files a run writes are as readable as the umask says."""

from __future__ import annotations

import json
import os
import shutil
import stat

import pytest
import torch

from data.schema import read_samples
from drive_r1.cli import main
from drive_r1.recipes.common import ModelSection, build_or_load, save_run_model, tokenizer_corpus
from grpo_core.dist import pick_device


def one_line_error(capsys, argv, *needles):
    """Run the CLI in this process: exit code 2 and one stderr line that holds every needle."""
    assert main(argv) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("drive-r1: error:"), lines
    for n in needles:
        assert n in lines[0], (n, lines[0])
    return lines[0]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("world")
    assert main(["data", "synth", "--out", str(d), "--train", "8", "--val", "2", "--seed", "5", "--image-size", "56",
                 "--no-progress"]) == 0
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=512),
                               tokenizer_corpus(read_samples(d / "train.jsonl")))
    save_run_model(model, tok, d / "init", "")
    return d


def sft(world, out, *extra):
    return ["train", "sft", "--config", "configs/micro/nocot.toml", "--set", f"out={out}",
            "--set", f"data.train={world / 'train.jsonl'}", "--set", f"model.init={world / 'init' / 'model'}",
            "--set", "train.progress=false", "--set", "train.batch_size=4", "--set", "train.micro_batch_size=4",
            *extra]


@pytest.mark.parametrize("setting, needles", [
    ("train.lr=inf", ("'lr'", "finite")),
    ("train.lr=nan", ("'lr'", "finite")),
    ("train.adam_betas=[0.9]", ("'adam_betas'", "two numbers")),
    ("train.adam_betas=[0.9, 1.5]", ("'adam_betas'",)),
    ("train.seed=-3", ("'seed'", ">= 0")),
    ("train.weight_decay=-5", ("'weight_decay'",)),
    ("train.device=tpu", ("'device'", "tpu")),
])
def test_an_out_of_range_training_key_is_named_before_anything_runs(world, tmp_path, capsys, setting, needles):
    one_line_error(capsys, sft(world, tmp_path / "o", "--set", setting), *needles)
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("setting, needles", [
    ("train.top_p=2", ("'top_p'",)),
    ("train.top_k=-1", ("'top_k'",)),
    ("train.adv_eps=-1", ("'adv_eps'",)),
    ("train.log_ratio_clamp=0", ("'log_ratio_clamp'",)),
    ("train.temperature=inf", ("'temperature'", "finite")),
    ("train.epsilon=5", ("'epsilon'", "< 1")),  # rho >= 1 - 5 clips nothing: a slip for 0.5
])
def test_an_out_of_range_grpo_key_is_named(world, tmp_path, capsys, setting, needles):
    argv = ["train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
            "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}",
            "--set", setting]
    one_line_error(capsys, argv, *needles)
    assert not (tmp_path / "g").exists()


def test_a_device_that_is_not_there_is_named(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="'train.device': 'cuda' requested but torch sees no CUDA device"):
        pick_device("cuda", 0)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    with pytest.raises(ValueError, match="local rank 2 but only 2 CUDA device"):
        pick_device("cuda", 2)


def _copy_model(world, dst):
    shutil.copytree(world / "init" / "model", dst)
    return dst


@pytest.mark.parametrize("damage", ["cut short", "empty", "garbage"])
def test_a_broken_weights_file_is_named(world, tmp_path, capsys, damage):
    d = _copy_model(world, tmp_path / "m")
    f = d / "model.safetensors"
    data = f.read_bytes()
    f.write_bytes({"cut short": data[: len(data) // 3], "empty": b"", "garbage": os.urandom(4096)}[damage])
    one_line_error(capsys, ["generate", "--model", str(d), "--prompt", "hi", "--max-new-tokens", "2"],
                   str(f), "not a readable safetensors file")
    one_line_error(capsys, ["eval", "--model", str(d), "--data", str(world / "val.jsonl")], str(f))


@pytest.mark.parametrize("config, needle", [
    ("[]", "not a JSON object"),
    ("{\"architecture\": \"DriveR1VLM\"}", "missing key 'lm'"),
    (None, "num_hidden_layers is 'four'"),  # the saved config with a string where a layer count goes
])
def test_a_broken_config_json_is_named(world, tmp_path, capsys, config, needle):
    d = _copy_model(world, tmp_path / "m")
    f = d / "config.json"
    if config is None:
        raw = json.loads(f.read_text())
        raw["lm"]["num_hidden_layers"] = "four"
        config = json.dumps(raw)
    f.write_text(config)
    one_line_error(capsys, ["generate", "--model", str(d), "--prompt", "hi"], str(f), needle)


def test_a_resume_from_a_cut_short_checkpoint_names_it_and_what_to_do(world, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(sft(world, out, "--set", "train.steps=2", "--set", "train.save_every=1")) == 0
    ckpt = out / "train" / "checkpoints" / "step-00000002"
    f = ckpt / "model.safetensors"
    f.write_bytes(f.read_bytes()[:1000])
    one_line_error(capsys, sft(world, out, "--set", "train.steps=3"), str(f), "delete", str(ckpt))
    shutil.rmtree(ckpt)  # as the message says: the run resumes from the checkpoint before it
    capsys.readouterr()
    assert main(sft(world, out, "--set", "train.steps=3")) == 0
    steps = [json.loads(ln)["step"] for ln in (out / "train" / "metrics.jsonl").read_text().splitlines()]
    assert steps == [1, 2, 3]


def test_a_resume_into_another_models_run_names_the_checkpoint(world, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(sft(world, out, "--set", "train.steps=1")) == 0
    other = tmp_path / "other"
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=600),
                               tokenizer_corpus(read_samples(world / "train.jsonl")))
    save_run_model(model, tok, other, "")
    capsys.readouterr()
    one_line_error(capsys, sft(world, out, "--set", "train.steps=2", "--set", f"model.init={other / 'model'}"),
                   "step-00000001", "does not fit this run's model", "train.out_dir")


def test_a_metrics_line_cut_short_by_a_killed_run_is_dropped_on_resume(world, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(sft(world, out, "--set", "train.steps=2", "--set", "train.save_every=1")) == 0
    metrics = out / "train" / "metrics.jsonl"
    good = metrics.read_text()
    metrics.write_text(good + good.splitlines()[0][:40])  # a third record, cut off mid-write
    assert main(sft(world, out, "--set", "train.steps=3")) == 0
    assert [json.loads(ln)["step"] for ln in metrics.read_text().splitlines()] == [1, 2, 3]
    lines = metrics.read_text().splitlines()
    metrics.write_text("\n".join([lines[0], "{not json", lines[1]]) + "\n")  # a bad line in the middle is not
    capsys.readouterr()
    one_line_error(capsys, sft(world, out, "--set", "train.steps=4"), f"{metrics}:2", "not a metrics record")


def test_a_saved_model_is_as_readable_as_the_umask_says(world, tmp_path):
    old = os.umask(0o027)
    try:
        model, tok = build_or_load(ModelSection(init=str(world / "init" / "model")), [])
        save_run_model(model, tok, tmp_path / "run", "")
    finally:
        os.umask(old)
    d = tmp_path / "run" / "model"
    assert stat.S_IMODE(d.stat().st_mode) == 0o750
    for name in ("config.json", "model.safetensors", "tokenizer.json"):
        assert stat.S_IMODE((d / name).stat().st_mode) == 0o640, name


def test_eval_qa_never_writes_over_its_data(world, tmp_path, capsys):
    data = tmp_path / "val.jsonl"
    shutil.copy(world / "val.jsonl", data)
    (tmp_path / "images").symlink_to(world / "images")
    before = data.read_bytes()
    one_line_error(capsys, ["eval-qa", "--model", str(world / "init" / "model"), "--data", str(data),
                            "--out", str(data)], "--out", "is the --data file")
    assert data.read_bytes() == before


def test_a_run_never_saves_over_the_model_it_starts_from(world, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(world / "init", run)
    before = (run / "model" / "model.safetensors").read_bytes()
    argv = sft(world, run, "--set", f"model.init={run / 'model'}", "--set", "train.steps=1")
    one_line_error(capsys, argv, "config key 'out'", "over model.init")
    assert (run / "model" / "model.safetensors").read_bytes() == before


def test_a_run_config_with_any_unicode_path_reads_back():
    """A path holding an emoji is written as itself, not as JSON's surrogate pair, which TOML refuses."""
    import tomllib

    from drive_r1.config import to_toml
    from drive_r1.recipes.sft import SFTRecipe

    recipe = SFTRecipe(out="runs/dä tä \U0001f697/run")
    assert tomllib.loads(to_toml(recipe))["out"] == "runs/dä tä \U0001f697/run"


def test_a_models_run_config_that_is_not_toml_is_named(world, tmp_path, capsys):
    run = tmp_path / "run"
    shutil.copytree(world / "init", run)
    (run / "config.toml").write_text('out = "\\ud83d"\n')  # what an older writer left for an emoji path
    one_line_error(capsys, ["eval", "--model", str(run / "model"), "--data", str(world / "val.jsonl")],
                   str(run / "config.toml"), "not valid TOML")


def _step_seven(text):
    doc = json.loads(text)
    doc["step"] = "seven"
    return json.dumps(doc)


@pytest.mark.parametrize("name, damage, needle", [
    ("state.json", lambda text: "[1, 2]", "not a checkpoint this run can resume"),
    ("state.json", _step_seven, "not a checkpoint this run can resume"),
    ("rng_rank0.json", lambda text: "{}", "missing key 'numpy'"),
])
def test_a_resume_from_a_damaged_checkpoint_record_names_it(world, tmp_path, capsys, name, damage, needle):
    out = tmp_path / "r"
    assert main(sft(world, out, "--set", "train.steps=1")) == 0
    ckpt = out / "train" / "checkpoints" / "step-00000001"
    (ckpt / name).write_text(damage((ckpt / name).read_text()))
    capsys.readouterr()
    assert main(sft(world, out, "--set", "train.steps=2")) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("drive-r1: error:") and str(ckpt) in err and needle in err, err


@pytest.mark.parametrize("key, value, needle", [
    ("num_key_value_heads", 0, "num_key_value_heads is 0; a model size must be an integer >= 1"),
    ("hidden_size", -256, "hidden_size is -256"),
    ("num_attention_heads", 3, "not a multiple"),
    ("rope_theta", float("nan"), "lm.rope_theta is nan, not a finite number"),
])
def test_a_config_json_with_sizes_no_model_has_is_named(world, tmp_path, capsys, key, value, needle):
    d = _copy_model(world, tmp_path / "m")
    f = d / "config.json"
    raw = json.loads(f.read_text())
    raw["lm"][key] = value
    f.write_text(json.dumps(raw))
    one_line_error(capsys, ["generate", "--model", str(d), "--prompt", "hi"], str(f), needle)


def test_a_negative_data_limit_and_a_non_finite_reward_weight_are_named(world, tmp_path, capsys):
    one_line_error(capsys, sft(world, tmp_path / "o", "--set", "data.limit=-1"), "'limit'", ">= 0")
    argv = ["train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
            "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}",
            "--set", "rewards.w_trajectory=nan"]
    one_line_error(capsys, argv, "w_trajectory", "finite")
    assert not (tmp_path / "o").exists() and not (tmp_path / "g").exists()


@pytest.mark.parametrize("key, value, needle", [
    ("cv_plan_prompt", "no", "cv_plan_prompt is 'no', not a bool"),  # bool("no") used to read as true
    ("max_tiles", 2.5, "max_tiles is 2.5, not a int"),
    ("waypoint_decimals", "2", "waypoint_decimals is '2', not a int"),
])
def test_a_config_json_value_of_the_wrong_type_is_named_not_coerced(world, tmp_path, capsys, key, value, needle):
    d = _copy_model(world, tmp_path / "m")
    f = d / "config.json"
    raw = json.loads(f.read_text())
    raw[key] = value
    f.write_text(json.dumps(raw))
    one_line_error(capsys, ["generate", "--model", str(d), "--prompt", "hi"], str(f), needle)


def _grpo(world, out, *settings):
    argv = ["train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={out}",
            "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}"]
    return argv + [a for kv in settings for a in ("--set", kv)]


def test_grpo_with_every_reward_off_or_weighted_zero_is_refused(world, tmp_path, capsys):
    """All advantages would be 0: a run that trains nothing and exits 0, as it used to."""
    off = [f"rewards.{c}=false" for c in ("trajectory", "format", "repetition", "meta_action")]
    one_line_error(capsys, _grpo(world, tmp_path / "g", *off), "[rewards]", "learn nothing")
    zero = [f"rewards.w_{c}=0" for c in ("trajectory", "format", "repetition", "meta_action")]
    one_line_error(capsys, _grpo(world, tmp_path / "g", *zero), "[rewards]", "learn nothing")
    assert not (tmp_path / "g").exists()
    # one reward left on is a run (the check is not "all the paper's four")
    from drive_r1.config import load_config
    from drive_r1.recipes.grpo import GRPORecipe
    recipe = load_config(GRPORecipe, "configs/micro/grpo.toml", off[1:])
    assert any(recipe.rewards.weights().values())


def test_grpo_stop_token_ids_outside_the_vocabulary_are_named(world, tmp_path, capsys):
    one_line_error(capsys, _grpo(world, tmp_path / "g", "train.stop_token_ids=[3, 99999]"),
                   "'train.stop_token_ids'", "[99999]", "0 to 511")
    assert not (tmp_path / "g" / "model").exists()


def test_an_eval_that_dies_midway_leaves_the_last_runs_files_as_they_were(world, tmp_path, monkeypatch):
    """Predictions and scores are written together at the end; an eval killed in its second variant used to leave
    new image predictions beside the old scores.json."""
    from drive_r1.recipes import evaluate as ev

    out = tmp_path / "e"
    argv = ["eval", "--model", str(world / "init" / "model"), "--data", str(world / "val.jsonl"), "--both",
            "--out", str(out), "--max-new-tokens", "4", "--limit", "1"]
    assert main(argv) == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert set(before) == {"predictions_image.jsonl", "predictions_no_image.jsonl", "scores.json"}
    real = ev.generate_predictions

    def dies_on_no_image(*args, **kwargs):
        if args[4] != "real":
            raise KeyboardInterrupt
        preds = real(*args, **kwargs)
        return [{**p, "text": p["text"] + " (the new run)"} for p in preds]

    monkeypatch.setattr(ev, "generate_predictions", dies_on_no_image)
    assert main(argv) == 130  # Ctrl-C in the second variant, after the first one's new predictions
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before


def test_a_command_group_alone_lists_its_commands(capsys):
    assert main(["train", "--help"]) == 0
    out = capsys.readouterr().out
    assert "train sft" in out and "train grpo" in out and "data synth" not in out


def test_viz_names_a_sample_whose_image_is_missing(world, tmp_path, capsys):
    lines = (world / "val.jsonl").read_text().splitlines()
    bad = json.loads(lines[1])
    bad["images"][0]["path"] = "images/nope.png"
    data = tmp_path / "val.jsonl"
    data.write_text("\n".join([lines[0], json.dumps(bad)]) + "\n")
    (tmp_path / "images").symlink_to(world / "images")
    one_line_error(capsys, ["viz", "--data", str(data), "--out", str(tmp_path / "pics")], f"{data}:2", "does not exist")
    assert not (tmp_path / "pics").exists()


def test_an_os_error_is_one_line_naming_the_path_without_errno(world, tmp_path, capsys):
    (tmp_path / "afile").write_text("")
    line = one_line_error(capsys, ["data", "synth", "--out", str(tmp_path / "afile" / "syn"), "--train", "2",
                                   "--val", "1", "--no-progress"], str(tmp_path / "afile"))
    assert "[Errno" not in line, line


def test_a_resume_past_the_last_step_says_nothing_is_left(world, tmp_path, capsys):
    out = tmp_path / "r"
    assert main(sft(world, out, "--set", "train.steps=2")) == 0
    capsys.readouterr()
    assert main(sft(world, out, "--set", "train.steps=1")) == 0
    assert "train.steps is 1, so nothing is left to train" in capsys.readouterr().out


def test_a_resume_with_other_recipe_settings_names_them(world, tmp_path, capsys):
    """Only [train] keys are the engine's to compare; a changed data.limit is the recipe's, and the run says so when
    it resumes. The record then holds the settings the newer checkpoints are trained with."""
    out = tmp_path / "r"
    assert main(sft(world, out, "--set", "train.steps=1")) == 0
    assert (out / "train" / "recipe.toml").is_file()
    capsys.readouterr()
    assert main(sft(world, out, "--set", "train.steps=2", "--set", "data.limit=6")) == 0
    said = capsys.readouterr().out
    assert "resumes with other settings" in said and "['data.limit']" in said, said
    assert main(sft(world, out, "--set", "train.steps=3", "--set", "data.limit=6")) == 0
    assert "resumes with other settings" not in capsys.readouterr().out
    assert main(sft(world, out, "--set", "train.steps=4")) == 0
    assert "['data.limit']" in capsys.readouterr().out
