"""The recipes' command lines: bad input gives one line naming the key / file / line; GRPO under torchrun writes
the same metrics structure as a single process."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from data.schema import read_samples
from drive_r1.recipes.common import ModelSection, build_or_load, save_run_model, tokenizer_corpus

REPO = Path(__file__).resolve().parent.parent
ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def cli(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "drive_r1.cli", *args], cwd=REPO, env=ENV, capture_output=True,
                          text=True, timeout=timeout)


def one_line_error(proc, *needles):
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("drive-r1: error:"), proc.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    d = tmp_path_factory.mktemp("world")
    proc = cli("data", "synth", "--out", str(d), "--train", "12", "--val", "4", "--seed", "3", "--image-size", "56",
               "--no-progress")
    assert proc.returncode == 0, proc.stderr
    samples = read_samples(d / "train.jsonl")
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=512), tokenizer_corpus(samples))
    save_run_model(model, tok, d / "init", "")
    return d


def test_bad_config_key(world, tmp_path):
    cfg = tmp_path / "bad.toml"
    cfg.write_text('stage = "qa"\n[train]\nstepz = 3\n')
    one_line_error(cli("train", "sft", "--config", str(cfg)), "bad.toml", "train.stepz")


def test_wrong_typed_value(world):
    one_line_error(cli("train", "sft", "--config", "configs/micro/stage1_qa.toml", "--set", "train.steps=many"),
                   "train.steps", "integer")
    one_line_error(cli("train", "sft", "--config", "configs/micro/stage1_qa.toml", "--set", "target=sideways"),
                   "sideways")


def test_vision_stage_with_a_frozen_vit_is_a_one_line_error(world, tmp_path):
    stage0_error(world, tmp_path, "model.freeze_vision=true", "freeze_vision")


def test_the_planner_text_format_travels_with_the_checkpoint(world, tmp_path):
    """A fresh model takes `model.waypoint_decimals` and `model.cv_plan` and saves them; a model started from it
    writes the same format in its prompts and targets without being told; a checkpoint whose config does not say
    is GPT-Driver's: 2 decimals, no constant-velocity plan."""
    from data.baselines import constant_velocity
    from data.text import format_points
    from drive_r1.recipes.common import ImageStore, plan_prompt
    from drive_r1.recipes.sft import SFTRecipe, build_examples
    from vlm.checkpoint import read_config

    samples = read_samples(world / "train.jsonl")
    one = ModelSection(preset="micro", vocab_size=512, waypoint_decimals=1, cv_plan="yes")
    model, tok = build_or_load(one, tokenizer_corpus(samples, 1))
    assert model.cfg.waypoint_decimals == 1 and model.cfg.cv_plan_prompt
    m1 = save_run_model(model, tok, tmp_path / "r1", "")
    saved = json.loads((m1 / "config.json").read_text())
    assert saved["waypoint_decimals"] == 1 and saved["cv_plan_prompt"] is True
    child = ModelSection(init=str(m1))
    model, tok = build_or_load(child, [])
    assert model.cfg.waypoint_decimals == 1 and model.cfg.cv_plan_prompt
    s = samples[0]
    history = format_points(s.ego_history[::-1], 1)
    assert history != format_points(s.ego_history[::-1], 2)
    prompt = tok.decode(plan_prompt(s, tok, model, ImageStore(56), cot=False).input_ids)
    assert history in prompt and format_points(s.ego_history[::-1], 2) not in prompt
    assert prompt.endswith(f"Constant-velocity plan: {format_points(constant_velocity(s), 1)}<|im_end|>"
                           "<|im_start|>assistant\n"), prompt[-200:]
    model_off, tok = build_or_load(ModelSection(init=str(m1), cv_plan="no"), [])
    assert "Constant-velocity" not in tok.decode(plan_prompt(s, tok, model_off, ImageStore(56), cot=False).input_ids)
    recipe = SFTRecipe(stage="plan", target="none", model=child)
    (_, target), *_ = build_examples(recipe, samples[:1], tok, model)
    assert format_points(s.future, 1) in tok.decode(target)
    # An explicit value overrides the init's; a config.json without the key (an older or a released one) reads 2.
    assert build_or_load(ModelSection(init=str(m1), waypoint_decimals=3), [])[0].cfg.waypoint_decimals == 3
    raw = json.loads((m1 / "config.json").read_text())
    raw.pop("waypoint_decimals", None)
    raw.pop("cv_plan_prompt", None)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "config.json").write_text(json.dumps(raw))
    old = read_config(tmp_path / "old" / "config.json")[0]
    assert old.waypoint_decimals == 2 and not old.cv_plan_prompt


def test_image_dropout_blanks_the_same_samples_in_stage_1_and_stage_2(world):
    """image_dropout shows a fixed share of samples blank images (zeros, the ImageNet mean after normalisation)
    with their true targets, in the QA stage as in the planning stage, and the same samples in both for one seed."""
    from drive_r1.recipes.sft import SFTRecipe, build_examples

    samples = read_samples(world / "train.jsonl")
    model, tok = build_or_load(ModelSection(init=str(world / "init" / "model")), [])

    def blank_ids(stage, dropout, seed=0):
        recipe = SFTRecipe(stage=stage, target="none", image_dropout=dropout)
        recipe.train.seed = seed
        examples = build_examples(recipe, samples, tok, model)
        assert len({e[0].sample.id for e in examples}) == len(samples)
        for prompt, *_ in examples:
            pix = prompt.pixels()
            assert pix is not None and pix.shape[0] == len(prompt.sample.images)
        return {p.sample.id for p, *_ in examples if not p.pixels().abs().sum()}

    assert blank_ids("qa", 0.0) == set() and blank_ids("plan", 0.0) == set()
    half = blank_ids("qa", 0.5)
    assert 0 < len(half) < len(samples)  # 12 samples: all or none blank at 0.5 has odds 2 x 2^-12
    assert blank_ids("plan", 0.5) == half
    assert blank_ids("qa", 1.0) == {s.id for s in samples}
    assert blank_ids("qa", 0.5, seed=1) != half  # the seed draws another set


def stage0_error(world, tmp_path, setting, *needles):
    """`train sft` of the micro stage-0 preset with one --set fails in one line naming `needles`, writing nothing."""
    one_line_error(cli("train", "sft", "--config", "configs/micro/stage0_vision.toml", "--set",
                       f"data.train={world / 'train.jsonl'}", "--set", f"out={tmp_path / 'v'}", "--set", setting),
                   *needles)
    assert not (tmp_path / "v").exists()


def test_bad_waypoint_decimals_is_a_one_line_error(world, tmp_path):
    stage0_error(world, tmp_path, "model.waypoint_decimals=7", "model.waypoint_decimals", "7")
    stage0_error(world, tmp_path, "model.cv_plan=maybe", "model.cv_plan", "maybe")


def test_missing_model_directory(world, tmp_path):
    one_line_error(cli("eval", "--model", str(tmp_path / "nope"), "--data", str(world / "val.jsonl")), "nope")
    one_line_error(cli("eval-qa", "--model", str(tmp_path / "nope"), "--data", str(world / "val.jsonl")), "nope")
    one_line_error(cli("data", "fast-slow", "--model", str(tmp_path / "nope"), "--data", str(world / "train.jsonl"),
                       "--out", str(tmp_path / "s2.jsonl")), "nope")
    assert not (tmp_path / "s2.jsonl").exists()
    one_line_error(cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
                       "--set", f"model.init={tmp_path / 'nope'}", "--set", f"data.train={world / 'train.jsonl'}"),
                   "nope")


def test_dataset_with_a_bad_line(world, tmp_path):
    lines = (world / "train.jsonl").read_text().splitlines()
    bad = json.loads(lines[2])
    del bad["future"]
    (tmp_path / "images").symlink_to(world / "images")
    data = tmp_path / "train.jsonl"
    data.write_text("\n".join([lines[0], lines[1], json.dumps(bad)] + lines[3:]) + "\n")
    proc = cli("train", "sft", "--config", "configs/micro/nocot.toml", "--set", f"out={tmp_path / 'o'}",
               "--set", f"data.train={data}", "--set", f"model.init={world / 'init' / 'model'}")
    one_line_error(proc, "train.jsonl:3", "future")


def _grpo(world, out, nproc, *extra):
    args = ["train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={out}",
            "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}",
            "--set", "train.steps=2", "--set", "train.progress=false", "--set", "train.max_new_tokens=12",
            "--set", "stratify_cot_mode=true", "--set", "mode_kl_weight=30",
            "--set", "constrain_trajectory=true", "--set", "stratify_waypoints=true", "--set", "waypoint_reward=plan",
            "--set", "waypoint_kl_weight=10",
            "--set", f"data.val={world / 'val.jsonl'}", "--set", "train.eval_every=1", *extra]
    if nproc == 1:
        cmd = [sys.executable, "-m", "drive_r1.cli", *args]
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "drive_r1.cli", *args]
    proc = subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    read = lambda name: [json.loads(line) for line in (out / "train" / name).read_text().splitlines()]  # noqa: E731
    return read("metrics.jsonl"), read("eval.jsonl")


def test_grpo_under_torchrun_same_metrics_structure(world, tmp_path):
    """The same metrics and held-out records under torchrun; before the first step both runs hold the same model,
    so their held-out checks (each rank decodes a shard, then all gather) score exactly the same."""
    single, single_eval = _grpo(world, tmp_path / "one", 1, "--set", "eval_samples=2")
    double, double_eval = _grpo(world, tmp_path / "two", 2, "--set", "eval_samples=2")
    assert len(single) == len(double) == 2
    assert [sorted(r) for r in single] == [sorted(r) for r in double]
    assert all("reward/strata_mixed_frac" in r for r in single + double)  # stratify_cot_mode reached the engine
    assert all("reward/block_alone_frac" in r for r in single + double)  # and stratify_waypoints
    assert [r["step"] for r in single_eval] == [r["step"] for r in double_eval] == [0, 1, 2]
    assert [sorted(r) for r in single_eval] == [sorted(r) for r in double_eval]
    keys = {"eval/l2_avg", "eval/collision_avg", "eval/parse_failures", "eval/reward_total", "eval/reward_format",
            "eval/paper_reward_total", "eval/sampled_reward_total", "perf/eval_s"}
    assert keys <= set(single_eval[0]), sorted(single_eval[0])
    # The sampled draws are batched by each rank's share, so they differ with the world size; the greedy check not.
    drop = lambda r: {k: v for k, v in r.items() if not k.startswith("perf/") and "sampled" not in k}  # noqa: E731
    assert drop(single_eval[0]) == drop(double_eval[0])
    assert all(-2.0 < r["eval/sampled_reward_total"] < 8.0 for r in single_eval + double_eval)  # finite, in range
    for run in ("one", "two"):  # the mode token's KL weight is part of the resolved config the run saved
        assert "mode_kl_weight = 30.0" in (tmp_path / run / "config.toml").read_text()
    # Both runs saw the same global batch (prompts_per_step rows split over the ranks).
    assert [r["train/seqs"] for r in single] == [r["train/seqs"] for r in double]
    assert (tmp_path / "two" / "model" / "model.safetensors").is_file()


def test_a_runs_saved_config_run_again_with_another_out_trains_a_new_run(world, tmp_path):
    """The saved config.toml keeps `train.out_dir` as given (empty), so running it again with `--set out=...`
    starts a run in the new directory instead of resuming, and overwriting, the first run's checkpoints."""
    first = tmp_path / "first"
    _grpo(world, first, 1)
    saved = (first / "config.toml").read_text()
    assert 'out_dir = ""' in saved
    before = (first / "model" / "model.safetensors").read_bytes()
    second = tmp_path / "second"
    proc = cli("train", "grpo", "--config", str(first / "config.toml"), "--set", f"out={second}",
               "--set", "train.greedy_rollout=true")
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "resumed" not in proc.stdout + proc.stderr
    assert len((second / "train" / "metrics.jsonl").read_text().splitlines()) == 2  # both steps ran here
    assert (first / "model" / "model.safetensors").read_bytes() == before
    assert "greedy_rollout = true" in (second / "config.toml").read_text()


def test_held_out_sampled_reward_is_drawn_alike_in_every_check(world, tmp_path, monkeypatch):
    """eval_samples: G completions per held-out sample, drawn as the rollouts are and seeded by position, not by
    step, so a check of the same policy draws the same completions, and a moved policy other ones. (A random micro
    model parses nothing, so every real reward is 0 here; a reward that reads the tokens stands in.)"""
    from drive_r1.recipes import grpo as recipe_grpo
    from grpo_core.dist import DistEnv
    from vlm import load_pretrained

    seen = []

    def token_reward(_tok, _cfg, _strata=False):
        def fn(prompts, comp, g):
            seen.append((len(prompts), g, comp.ids.shape[0]))
            even = ((comp.ids % 2 == 0) & comp.mask).sum(1).double() / comp.mask.sum(1).clamp(min=1)
            return even.numpy(), {}
        return fn

    monkeypatch.setattr(recipe_grpo, "make_reward_fn", token_reward)
    model, tok = load_pretrained(world / "init" / "model")
    samples = read_samples(world / "val.jsonl")
    recipe = recipe_grpo.GRPORecipe(eval_samples=3)
    recipe.train.max_new_tokens, recipe.train.prompts_per_step, recipe.train.stop_token_ids = 8, 2, (tok.pad_id,)
    sampled = recipe_grpo.sampled_reward_fn(tok, samples, recipe, DistEnv())
    with torch.no_grad():
        first, again = sampled(model), sampled(model)
        assert seen == [(2, 3, 6), (2, 3, 6)] * 2  # 4 samples in batches of 2 prompts, 3 completions each
        assert 0.0 < first < 1.0 and again == first
        model.language_model.lm_head.weight.add_(torch.randn_like(model.language_model.lm_head.weight))
        assert sampled(model) != first
    one_line_error(cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
                       "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}",
                       "--set", "eval_samples=-1"), "eval_samples")


def test_grpo_held_out_check_without_val_data_is_a_one_line_error(world, tmp_path):
    one_line_error(cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
                       "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}",
                       "--set", "train.eval_every=5"), "data.val")


def test_eval_under_torchrun_equals_single_process(world, tmp_path):
    """Each rank generates a shard; the gathered predictions are the single-process ones, in sample order."""
    args = ["eval", "--model", str(world / "init" / "model"), "--data", str(world / "val.jsonl"),
            "--max-new-tokens", "12", "--json"]
    one = cli(*args, "--out", str(tmp_path / "one"))
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "-m", "drive_r1.cli", *args, "--out", str(tmp_path / "two")],
                         cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr[-2000:]
    a = (tmp_path / "one" / "predictions_image.jsonl").read_text().splitlines()
    b = (tmp_path / "two" / "predictions_image.jsonl").read_text().splitlines()
    assert len(a) == 4 and a == b
    scores = [json.loads(p.stdout.strip().splitlines()[-1])["image"] for p in (one, two)]
    for s in scores:
        s.pop("seconds")  # wall time, the one field that may differ
    assert scores[0] == scores[1]


def test_eval_given_cot_writes_the_reference_reasoning_and_the_model_the_waypoints(world, tmp_path):
    from data.text import TRAJ_OPEN, format_target

    proc = cli("eval", "--model", str(world / "init" / "model"), "--data", str(world / "val.jsonl"),
               "--max-new-tokens", "8", "--given-cot", "long", "--out", str(tmp_path / "e"))
    assert proc.returncode == 0, proc.stderr
    samples = {s.id: s for s in read_samples(world / "val.jsonl")}
    rows = [json.loads(x) for x in (tmp_path / "e" / "predictions_image.jsonl").read_text().splitlines()]
    assert len(rows) == 4
    for r in rows:
        target = format_target(samples[r["id"]], "long")
        prefix = target[: target.index(TRAJ_OPEN) + len(TRAJ_OPEN)]
        assert r["text"].startswith(prefix) and len(r["text"]) > len(prefix)  # then the model's own tokens
    # the reasoning it was given names the reference's cue and action in every sample
    scores = json.loads((tmp_path / "e" / "scores.json").read_text())
    r = scores["image"]["reasoning"]
    assert (r["n"], r["cue"], r["decision"]) == (4, 1.0, 1.0)
    assert all(list(said) == [fam] for fam, said in r["said"].items())  # every family said as itself
    assert sum(c for said in r["said"].values() for c in said.values()) == 4


def test_eval_given_cot_on_a_no_cot_model_is_a_one_line_error(world, tmp_path):
    run = tmp_path / "nocot"
    (run / "model").mkdir(parents=True)
    for f in (world / "init" / "model").iterdir():
        (run / "model" / f.name).write_bytes(f.read_bytes())
    (run / "config.toml").write_text('target = "none"\n')
    one_line_error(cli("eval", "--model", str(run / "model"), "--data", str(world / "val.jsonl"), "--given-cot",
                       "short"), "--given-cot")


@pytest.mark.parametrize("bad", [["mode_kl_weight=-1"], ["mode_kl_weight=30", "train.beta=0"],
                                 ["mode_kl_weight=30", "cot=false"]])
def test_mode_kl_weight_without_a_kl_term_or_a_cot_is_a_one_line_error(world, tmp_path, bad):
    sets = [x for kv in bad for x in ("--set", kv)]
    proc = cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
               "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}", *sets)
    one_line_error(proc, "mode_kl_weight")


def test_mode_kl_weights_mark_the_first_mode_token_of_each_row(world):
    import torch

    from drive_r1.recipes.grpo import mode_kl_weights, mode_token_ids
    from vlm import Tokenizer

    tok = Tokenizer.from_file(world / "init" / "model" / "tokenizer.json")
    t, e = mode_token_ids(tok)
    assert tok.decode([t]) == " Traffic" and tok.decode([e]) == " Ego"
    ids = torch.tensor([[5, t, 7, e, 9], [5, 6, e, 7, t], [5, 6, 7, 8, 9], [t, 6, 7, 0, 0]])
    mask = torch.tensor([[1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [0, 1, 1, 0, 0]]).bool()
    w = mode_kl_weights(ids, mask, (t, e), 30.0)
    assert w.tolist() == [[1, 30, 1, 1, 1], [1, 1, 30, 1, 1], [1, 1, 1, 1, 1], [1, 1, 1, 1, 1]]


def test_cot_mode_strata_reads_the_mode_of_each_completion():
    from data.cot import LONG_LABELS
    from drive_r1.recipes.grpo import cot_mode_strata

    short = "<think>Light: none. Nothing blocks my lane, so I keep speed.</think>\n<trajectory>[(1.00, 0.00)]"
    long = f"<think>Light: none. {LONG_LABELS[0]} Nothing to obey. Meta-action: straight, keep speed.</think>"
    no_think = "<trajectory>[(1.00, 0.00)]</trajectory>"
    from rewards.parse import parse_many

    assert cot_mode_strata(parse_many([short, long, no_think, long])).tolist() == [0, 1, 0, 1]


def test_meta_action_strata_give_one_id_per_stated_pair_and_a_lone_id_otherwise():
    from drive_r1.recipes.grpo import meta_action_strata
    from rewards.parse import parse_many

    def cot(decision):
        return f"<think>Light: none. Ego decision: go. Meta-action: {decision}.</think>\n<trajectory>[(1.00, 0.00)]"
    texts = [cot("straight, keep speed"), cot("left turn, stop"), cot("straight, keep speed"), "no think",
             cot("straight, stop"), "<think>I do not know.</think>"]
    s = meta_action_strata(parse_many(texts)).tolist()
    assert s[0] == s[2] and len({s[0], s[1], s[4]}) == 3  # equal pairs share an id, others differ
    assert s[3] == -4 and s[5] == -6  # no stated pair: an id of its own, so it is compared with no other row
    assert all(0 <= x < 20 for x in (s[0], s[1], s[4]))  # 5 lateral x 4 longitudinal phrases


def test_waypoint_credit_of_the_reward_fn_is_the_meta_action_and_the_plan_terms(world):
    """The reward function's BlockCredit: the meta-action strata and, for waypoint_reward = "plan", the weighted
    trajectory (and collision) terms of the same completions, the total unchanged."""
    import types

    import numpy as np

    from data.text import format_trajectory
    from drive_r1.recipes.grpo import make_reward_fn, meta_action_strata
    from grpo_core.rollout import BlockCredit
    from rewards import RewardConfig, compute_rewards
    from rewards.parse import parse_many
    from vlm import Tokenizer
    from vlm.sampler import Completions

    tok = Tokenizer.from_file(world / "init" / "model" / "tokenizer.json")
    s = read_samples(world / "train.jsonl")[0]
    plan = format_trajectory(s.future)
    texts = [f"<think>Light: none. Meta-action: {d}.</think>\n{plan}"  # format_trajectory writes the tags
             for d in ("straight, keep speed", "straight, stop", "straight, keep speed")]
    texts[2] = texts[2].replace(plan, format_trajectory([[x + 1.0, y] for x, y in s.future]))
    rows = [tok.encode(t) for t in texts]
    n = max(map(len, rows))
    ids = torch.tensor([r + [0] * (n - len(r)) for r in rows])
    comp = Completions(ids, ids != -1, torch.zeros(ids.shape), torch.tensor([len(r) for r in rows]),
                       torch.ones(3, dtype=torch.bool))
    prompts = [types.SimpleNamespace(sample=s)]
    cfg = RewardConfig(distance="mean", w_trajectory=2.0, collision=True, w_collision=0.5)
    total, comps, strata, block = make_reward_fn(tok, cfg, False, True, "plan")(prompts, comp, 3)
    ref_total, ref = compute_rewards(parse_many(texts), [s] * 3, cfg)
    np.testing.assert_allclose(total, ref_total)
    assert strata is None and isinstance(block, BlockCredit)
    assert block.strata.tolist() == meta_action_strata(parse_many(texts)).tolist()
    np.testing.assert_allclose(block.rewards, 2.0 * ref["trajectory"] + 0.5 * ref["collision"])
    assert block.rewards[0] > block.rewards[2]  # the exact plan beats the one 1 m ahead
    assert make_reward_fn(tok, cfg)(prompts, comp, 3)[2:] == ()  # the paper's credit: no strata, no BlockCredit
    _, _, _, only_strata = make_reward_fn(tok, cfg, False, True)(prompts, comp, 3)
    assert only_strata.rewards is None


def test_waypoint_kl_weights_weigh_the_tokens_inside_the_grammar():
    from drive_r1.recipes.grpo import waypoint_kl_weights

    ids = torch.tensor([[1, 7, 3, 4], [1, 2, 3, 4]])
    mask = torch.ones(2, 4, dtype=torch.bool)
    states = torch.tensor([[0, 0, 1, 1], [0, 0, 0, 0]])  # row 0's block opens after token 7 (the rollout's states)
    assert waypoint_kl_weights(30.0)(ids, mask, states).tolist() == [[1, 1, 30, 30], [1, 1, 1, 1]]
    then = lambda i, m, s: torch.full(i.shape, 2.0)  # noqa: E731  (e.g. the mode token's weights)
    assert waypoint_kl_weights(30.0, then)(ids, mask, states).tolist() == [[2, 2, 60, 60], [2, 2, 2, 2]]


@pytest.mark.parametrize("bad, key", [
    (["stratify_waypoints=true"], "stratify_waypoints"),
    (["stratify_waypoints=true", "constrain_trajectory=true", "cot=false"], "stratify_waypoints"),
    (["waypoint_reward=plan"], "waypoint_reward"),
    (["waypoint_reward=plans", "constrain_trajectory=true"], "waypoint_reward"),
    (["waypoint_reward=plan", "constrain_trajectory=true", "rewards.trajectory=false"], "waypoint_reward"),
    (["waypoint_kl_weight=30"], "waypoint_kl_weight"),
    (["waypoint_kl_weight=-1", "constrain_trajectory=true"], "waypoint_kl_weight"),
    (["waypoint_kl_weight=30", "constrain_trajectory=true", "train.beta=0"], "waypoint_kl_weight"),
])
def test_waypoint_credit_without_the_grammar_a_cot_or_a_plan_term_is_a_one_line_error(world, tmp_path, bad, key):
    sets = [x for kv in bad for x in ("--set", kv)]
    proc = cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
               "--set", f"model.init={world / 'init' / 'model'}", "--set", f"data.train={world / 'train.jsonl'}", *sets)
    one_line_error(proc, key)
    assert not (tmp_path / "g").exists()


@pytest.mark.parametrize("which", ["2B", "4B"])
def test_recipes_run_from_released_internvl2_2b_and_4b_layouts(world, tmp_path, which):
    """`model.init` at an InternVL2-2B or -4B directory in its released layout (micro sizes, random weights):
    stage-2 SFT, a GRPO step and eval run through it, in its chat template. The 4B directory has the world's
    tokenizer.json, which lacks Phi-3's <|user|> / <|end|>, so the model gets their embedding rows. The 2B one has
    InternLM2's form: a sentencepiece tokenizer.model (trained on the world's text) and a tokenizer_config.json with
    <s> as BOS and InternVL's image tokens; it gets rows for the project's tokens it lacks (<think>, ...)."""
    import shutil

    from vlm_testlib import internlm2_llm_config, internlm2_tokenizer_dir, internvl_dir, phi3_llm_config

    from vlm import load_pretrained

    src = tmp_path / "released"
    src.mkdir()
    if which == "2B":
        _, vocab = internlm2_tokenizer_dir(src, tokenizer_corpus(read_samples(world / "train.jsonl")), 600)
        llm = {**internlm2_llm_config(vocab), "max_position_embeddings": 2048}
        grown = 5  # <|endoftext|>, <think>, </think>, <trajectory>, </trajectory>
    else:
        vocab = load_pretrained(world / "init" / "model")[1].vocab_size
        shutil.copy(world / "init" / "model" / "tokenizer.json", src / "tokenizer.json")
        llm, grown = phi3_llm_config(vocab), 4  # <|system|>, <|user|>, <|assistant|>, <|end|>
    internvl_dir(src, llm, "internlm2-chat" if which == "2B" else "phi3-chat")
    data = ["--set", f"data.train={world / 'train.jsonl'}", "--set", "train.progress=false"]
    sft = cli("train", "sft", "--config", "configs/micro/stage2.toml", "--set", f"out={tmp_path / 'sft'}",
              "--set", f"model.init={src}", "--set", "train.steps=2", "--set", "target=long", *data)
    assert sft.returncode == 0, sft.stderr[-2000:]
    assert f"added {grown} embedding rows" in sft.stderr, sft.stderr[-2000:]
    saved = json.loads((tmp_path / "sft" / "model" / "config.json").read_text())
    assert saved["lm_architecture"] == llm["architectures"][0]
    assert saved["chat_template"] == ("chatml" if which == "2B" else "phi3")
    assert saved["lm"]["vocab_size"] == vocab + grown
    grpo = cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'grpo'}",
               "--set", f"model.init={tmp_path / 'sft' / 'model'}", "--set", "train.steps=1",
               "--set", "train.max_new_tokens=12", "--set", "train.eval_every=0", *data)
    assert grpo.returncode == 0, grpo.stderr[-2000:]
    assert "added" not in grpo.stderr  # the SFT checkpoint already has the rows
    (step,) = [json.loads(line) for line in (tmp_path / "grpo" / "train" / "metrics.jsonl").read_text().splitlines()]
    assert all(isinstance(v, float) and v == v for k, v in step.items() if k.startswith(("train/", "reward/")))
    ev = cli("eval", "--model", str(tmp_path / "grpo" / "model"), "--data", str(world / "val.jsonl"), "--out",
             str(tmp_path / "ev"), "--max-new-tokens", "16")
    assert ev.returncode == 0, ev.stderr[-2000:]
    preds = [json.loads(line) for line in (tmp_path / "ev" / "predictions_image.jsonl").read_text().splitlines()]
    assert len(preds) == 4
    from drive_r1.recipes.common import ImageStore, plan_prompt

    model, tok = load_pretrained(tmp_path / "grpo" / "model")
    s = read_samples(world / "val.jsonl")[0]
    text = tok.decode(plan_prompt(s, tok, model, ImageStore(56), cot=True).input_ids)
    if which == "4B":  # the prompts were phi3-chat: the model's turn opened with <|assistant|>
        assert text.startswith("<|system|>\n") or text.startswith("<|user|>\n"), text[:80]
        assert text.endswith("<|end|><|assistant|>\n") and "<|im_start|>" not in text
    else:  # InternLM2's: <s> opens the conversation, and the trained model kept it
        assert text.startswith("<s><|im_start|>system\n"), text[:80]
        assert text.endswith("<|im_end|><|im_start|>assistant\n")


def test_sft_and_grpo_under_torchrun_with_fsdp(world, tmp_path):
    """`--set train.fsdp=true` under torchrun: stage-2 SFT and a GRPO step shard the micro VLM over 2 ranks, log
    the losses a replicated run logs (fp32: the reduction order differs, so to 1e-5), and save one whole model."""
    from safetensors.torch import load_file

    def run(kind, out, *extra):
        cfg = "configs/micro/stage2.toml" if kind == "sft" else "configs/micro/grpo.toml"
        init = world / "init" / "model" if kind == "sft" else tmp_path / "sft-fsdp" / "model"
        args = ["train", kind, "--config", cfg, "--set", f"out={out}", "--set", f"model.init={init}",
                "--set", f"data.train={world / 'train.jsonl'}", "--set", "train.progress=false",
                "--set", "train.steps=2", *extra]
        if kind == "sft":
            args += ["--set", "target=long"]
        else:
            args += ["--set", "train.max_new_tokens=12", "--set", f"data.val={world / 'val.jsonl'}",
                     "--set", "train.eval_every=1"]
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2", "-m",
               "drive_r1.cli", *args]
        proc = subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-3000:]
        return [json.loads(line) for line in (out / "train" / "metrics.jsonl").read_text().splitlines()]

    for kind in ("sft", "grpo"):
        sharded = run(kind, tmp_path / f"{kind}-fsdp", "--set", "train.fsdp=true")
        plain = run(kind, tmp_path / f"{kind}-plain")
        key = "train/loss"
        assert [r[key] for r in sharded] == pytest.approx([r[key] for r in plain], rel=1e-5, abs=1e-7)
        # abs: the micro GRPO run's rewards are all 0 (12 tokens never close a plan), so its only gradient is the
        # KL term's at policy = reference, rounding noise of 1e-9 to 1e-6 that either run may round to exactly 0
        assert [r["train/grad_norm"] for r in sharded] == pytest.approx([r["train/grad_norm"] for r in plain],
                                                                        rel=1e-5, abs=1e-5)
        a, b = (load_file(str(tmp_path / f"{kind}-{m}" / "model" / "model.safetensors")) for m in ("fsdp", "plain"))
        assert a.keys() == b.keys()
        assert all(a[k].shape == b[k].shape for k in a)  # whole tensors, not one rank's shards
        assert max((a[k] - b[k]).abs().max().item() for k in a) < 1e-3
    # the held-out check ran sharded (every unit gathered) and scored the same plans
    ev = [[json.loads(x) for x in (tmp_path / f"grpo-{m}" / "train" / "eval.jsonl").read_text().splitlines()]
          for m in ("fsdp", "plain")]
    assert [r["step"] for r in ev[0]] == [r["step"] for r in ev[1]] == [0, 1, 2]
    assert ev[0][0]["eval/reward_total"] == pytest.approx(ev[1][0]["eval/reward_total"], rel=1e-6)
    # and so did the sampled draws (micro's eval_samples = 2), each rank its equal share
    assert ev[0][0]["eval/sampled_reward_total"] == pytest.approx(ev[1][0]["eval/sampled_reward_total"], rel=1e-6)


def test_cap_examples_cuts_answers_and_leaves_out_prompts_that_fill_the_length():
    from types import SimpleNamespace

    from drive_r1.recipes.sft import cap_examples

    def ex(n_prompt, n_answer, sid, weighted=False):
        p = SimpleNamespace(input_ids=[1] * n_prompt, sample=SimpleNamespace(id=sid))
        ids = list(range(10, 10 + n_answer))
        return (p, ids, [0.5] * n_answer) if weighted else (p, ids)

    examples = [ex(6, 3, "fits"), ex(6, 4, "exactly"), ex(6, 9, "cut", weighted=True), ex(10, 2, "full"),
                ex(12, 1, "over")]
    kept, cut, dropped = cap_examples(examples, 10)
    assert [e[0].sample.id for e in kept] == ["fits", "exactly", "cut"] and dropped == ["full", "over"]
    assert cut == 1 and kept[2][1] == [10, 11, 12, 13] and kept[2][2] == [0.5] * 4  # weights cut alike
    assert kept[0] is examples[0] and kept[1] is examples[1]  # what fits is untouched
    assert cap_examples(examples, 100) == (examples, 0, [])


def test_max_seq_len_in_a_run_says_what_it_cut_and_refuses_a_length_no_prompt_fits(world, tmp_path):
    from drive_r1.recipes.common import ImageStore, plan_prompt
    from vlm import load_pretrained

    model, tok = load_pretrained(world / "init" / "model")
    longest = max(len(plan_prompt(s, tok, model, ImageStore.for_model(model), cot=True).input_ids)
                  for s in read_samples(world / "train.jsonl"))
    base = ("train", "sft", "--config", "configs/micro/stage2.toml", "--set", f"data.train={world / 'train.jsonl'}",
            "--set", f"model.init={world / 'init' / 'model'}", "--set", "target=long", "--set", "train.steps=1",
            "--set", "train.progress=false")
    run = cli(*base, "--set", f"out={tmp_path / 'cut'}", "--set", f"max_seq_len={longest + 3}")
    assert run.returncode == 0, run.stderr[-2000:]
    assert "12 answers cut to fit max_seq_len" in run.stderr and "0 examples left out" in run.stderr, run.stderr
    one_line_error(cli(*base, "--set", f"out={tmp_path / 'none'}", "--set", "max_seq_len=20"), "'max_seq_len'",
                   "every prompt")
    one_line_error(cli(*base, "--set", f"out={tmp_path / 'neg'}", "--set", "max_seq_len=-1"), "max_seq_len")


def test_tiles_in_the_vision_stage_are_a_one_line_error(world, tmp_path):
    stage0_error(world, tmp_path, "model.max_tiles=4", "model.max_tiles", "stage 'vision'")
    stage0_error(world, tmp_path, "model.max_tiles=99", "model.max_tiles", "99")


def test_a_qa_turn_past_max_seq_len_is_split_into_turns_that_fit(world):
    from drive_r1.recipes.common import ImageStore
    from drive_r1.recipes.sft import qa_examples
    from vlm import load_pretrained

    model, tok = load_pretrained(world / "init" / "model")
    s = read_samples(world / "train.jsonl")[0]
    store, per_tile = ImageStore.for_model(model), model.cfg.image_tokens_per_image
    (whole,) = qa_examples(s, tok, store, per_tile, {}, 10_000)
    full = len(whole[0].input_ids) + len(whole[1])
    assert qa_examples(s, tok, store, per_tile, {}, full)[0][1] == whole[1]  # fits exactly: one turn
    parts = qa_examples(s, tok, store, per_tile, {}, full - 1)
    assert len(parts) >= 2 and all(len(p.input_ids) + len(ids) <= full - 1 for p, ids in parts)
    assert [qa for p, _ in parts for qa in p.sample.qa] == s.qa  # every question once, in order
    n_img = whole[0].input_ids.count(model.cfg.img_context_token_id)
    assert all(p.input_ids.count(model.cfg.img_context_token_id) == n_img for p, _ in parts)  # each sees the images
    singles = qa_examples(s, tok, store, per_tile, {}, 1)  # nothing fits: down to one question a turn
    assert [len(p.sample.qa) for p, _ in singles] == [1] * len(s.qa)


def test_grpo_leaves_out_prompts_with_no_room_for_the_new_tokens(world, tmp_path, capsys):
    from types import SimpleNamespace

    from drive_r1.recipes.grpo import GRPORecipe, fit_context

    recipe = GRPORecipe()
    recipe.train.max_new_tokens, recipe.data.train = 20, "t.jsonl"
    model = SimpleNamespace(cfg=SimpleNamespace(lm=SimpleNamespace(max_position_embeddings=100), jump_position=-1))
    prompts = [SimpleNamespace(input_ids=[1] * n, sample=SimpleNamespace(id=f"s{n}")) for n in (50, 80, 81, 90)]
    assert fit_context(recipe, prompts, model) == prompts[:2]  # 80 + 20 fills the context exactly
    assert "2 prompts left out" in capsys.readouterr().err
    model.cfg.jump_position = 5  # the trajectory's tokens sit 5 positions further on
    assert fit_context(recipe, prompts, model, say=False) == prompts[:1] and not capsys.readouterr().err
    one_line_error(cli("train", "grpo", "--config", "configs/micro/grpo.toml", "--set", f"out={tmp_path / 'g'}",
                       "--set", f"model.init={world / 'init' / 'model'}", "--set",
                       f"data.train={world / 'train.jsonl'}", "--set", "train.max_new_tokens=1000"),
                   "'train.max_new_tokens'", "context of 1024")
    assert not (tmp_path / "g").exists()
