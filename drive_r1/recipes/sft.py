"""`drive-r1 train sft --config FILE.toml [--set key=value ...]`: supervised fine-tuning.

Stages (the `stage` key):
  vision  stage 0, for a model trained from scratch (not in the paper, which starts from pretrained InternVL2):
        the ViT and its projector learn the answers of the perception questions through one linear detector per
        answer, maximum over image tokens; the LM does not train (`drive_r1.recipes.vision`);
  qa    stage-1: the domain QA of every sample (answerable only from the images), so the model learns to look;
        one example per sample: its questions numbered in one turn, the answers numbered in the reply;
  plan  planning targets: `target = none` (trajectory only: the no-CoT model), `short`, `long`, or `mix`
        (each sample's `cot_mode`, written by `drive-r1 data fast-slow`: the fast-and-slow stage-2 data).

Writes OUT/model (checkpoint), OUT/config.toml (resolved config) and OUT/train/metrics.jsonl. Runs unchanged under
`torchrun --nproc_per_node N`.
"""

from __future__ import annotations

import random
import sys
from bisect import bisect_left
from dataclasses import dataclass, field, replace

from data.schema import read_samples
from data.text import WAYPOINT_DECIMALS, format_target
from drive_r1.config import ConfigError
from drive_r1.recipes.common import (
    DataSection,
    DrivePrompt,
    ImageStore,
    ModelSection,
    build_or_load,
    check_out_keeps_init,
    check_text_format,
    completion_ids,
    finish_run,
    note_recipe,
    parse_recipe_args,
    plan_prompt,
    qa_answer_text,
    qa_messages,
    rank_zero,
    require,
    resolved_toml,
    tokenizer_corpus,
)
from drive_r1.recipes.vision import answer_weights, detector_tasks, vision_train
from grpo_core.config import SFTConfig
from grpo_core.dist import init_distributed
from grpo_core.numbers import NumberTokens
from grpo_core.sft import sft_train
from vlm import encode_prompt
from vlm.tokenizer import TRAJ_OPEN

STAGES = ("vision", "qa", "plan")
TARGETS = ("none", "short", "long", "mix")


@dataclass
class SFTRecipe:
    out: str = ""  # run directory: model/, config.toml, train/metrics.jsonl
    stage: str = "plan"  # vision (stage 0: ViT detectors) | qa (stage-1 domain QA) | plan (trajectory targets)
    target: str = "mix"  # for stage plan: none | short | long | mix (per-sample cot_mode)
    # Fraction of samples shown blank images, with their true targets (the same samples every epoch, and the same
    # in every stage of one seed); in stage 0 (vision) a blank image's targets are the answers' priors. A VLM
    # pretrained on text has seen prompts without images; a model trained from scratch has not, and a blank image
    # would then measure its robustness to an unseen input rather than how much it relies on what it sees.
    # tiny-vision sets it in stage 2 only. In stages 0 and 1 too, a blank image read as no evidence there, but the
    # CoT rows still wrote "Lane: blocked" for blank images (docs/EXPERIMENTS.md, "Blank images and a blocked
    # lane"). 0 turns it off.
    image_dropout: float = 0.0  # stages vision, qa and plan: fraction of samples shown blank images (0 = off)
    # Stage 0 only: weigh each answer's loss by (its count in the training QA)^-vision_balance within its question,
    # so rare facts (a pedestrian in the road, a blocked lane) are not drowned by "no". 0: plain cross-entropy.
    vision_balance: float = 0.0  # stage vision: answer loss weight (its count)^-vision_balance per question; 0 = off
    # Stage-1 only: the same weights on the tokens of each answer line (a question's answers keep their total
    # weight; free-text answers weigh 1). Without it the demo's stage-1 answers "no" to every pedestrian and
    # blocked-lane question of val; with it, it says them, and says the rare answer of other questions too often
    # (docs/EXPERIMENTS.md, "Rare facts in stage-1"). Off in every preset.
    qa_balance: float = 0.0  # stage qa: answer-token loss weight (its count)^-qa_balance per question; 0 = off
    # Longest example, prompt (image tokens included) and answer, in tokens, as InternVL's --max_seq_length.
    # Stage 1: a sample whose questions pass it in one turn is split into shorter turns (each with the images).
    # Then a longer answer loses its tail, and an example whose prompt alone reaches it is left out; how many of
    # each is said on stderr. 0 = the model's context (max_position_embeddings).
    max_seq_len: int = 0  # tokens per example, prompt + answer; 0 = the model's context
    model: ModelSection = field(default_factory=ModelSection)  # what to start from
    data: DataSection = field(default_factory=DataSection)  # what to train on
    train: SFTConfig = field(default_factory=lambda: SFTConfig(lr=1e-3, steps=200, batch_size=16, warmup_steps=10),
                             metadata={"help": "the SFT engine (grpo_core.config.SFTConfig)"})

    def validate(self) -> None:
        if self.stage not in STAGES:
            raise ValueError(f"stage {self.stage!r} is not one of {list(STAGES)}")
        if self.target not in TARGETS:
            raise ValueError(f"target {self.target!r} is not one of {list(TARGETS)}")
        if not 0.0 <= self.image_dropout <= 1.0:
            raise ValueError(f"image_dropout must be in [0, 1], got {self.image_dropout}")
        if self.max_seq_len < 0:
            raise ValueError(f"max_seq_len must be 0 (the model's context) or a token count, got {self.max_seq_len}")
        for key in ("vision_balance", "qa_balance"):
            if not 0.0 <= getattr(self, key) <= 1.0:
                raise ValueError(f"{key} must be in [0, 1], got {getattr(self, key)}")


def qa_target(tok, sample, pair_weight: dict[tuple[str, str], float]) -> tuple[list[int], list[float]]:
    """Stage-1 target ids (`qa_answer_text` + end of turn) and one loss weight per id: the weight of the answer
    line the token starts in (`pair_weight`, default 1); the end-of-turn token weighs 1."""
    text = qa_answer_text(sample)
    ids, spans = tok.encode_with_offsets(text)
    line_w = [pair_weight.get((qa["q"], qa["a"]), 1.0) for qa in sample.qa]
    breaks = [i for i, c in enumerate(text) if c == "\n"]  # a newline token belongs to the line it ends
    weights = [line_w[min(bisect_left(breaks, start), len(line_w) - 1)] for start, _ in spans]
    return ids + [tok.end_of_turn_id], weights + [1.0]


def seq_limit(recipe: SFTRecipe, model) -> int:
    """The longest example in tokens: the recipe's max_seq_len, or the model's context."""
    return recipe.max_seq_len or model.cfg.lm.max_position_embeddings


def cap_examples(examples: list[tuple], max_len: int) -> tuple[list[tuple], int, list[str]]:
    """Examples (prompt, ids[, weights]) fitted to `max_len` tokens of prompt + answer: a longer answer is cut at
    the end (its weights with it); an example whose prompt leaves no answer token is left out. Returns (the kept
    examples, how many were cut, the ids of the samples left out)."""
    kept, cut, dropped = [], 0, []
    for e in examples:
        room = max_len - len(e[0].input_ids)
        if room < 1:
            dropped.append(e[0].sample.id if getattr(e[0], "sample", None) is not None else "?")
            continue
        if len(e[1]) > room:
            e = (e[0], *(part[:room] for part in e[1:]))
            cut += 1
        kept.append(e)
    return kept, cut, dropped


def qa_examples(s, tok, images: ImageStore, per_tile: int, pair_weight: dict, max_len: int,
                image_mode: str = "real") -> list[tuple]:
    """Stage-1 examples of sample `s`: all its questions in one turn, or, where that turn would pass `max_len`
    tokens, its questions halved (in order) until each part fits or is one question. Every part shows the images
    (blank ones with image_mode "blank")."""
    prompt = DrivePrompt(encode_prompt(tok, qa_messages(s), images.image_tokens(s, per_tile)), None, s,
                         images if s.images else None, image_mode)
    example = (prompt, *qa_target(tok, s, pair_weight)) if pair_weight else \
        (prompt, completion_ids(tok, qa_answer_text(s)))
    if len(prompt.input_ids) + len(example[1]) <= max_len or len(s.qa) < 2:
        return [example]
    half = len(s.qa) // 2
    return [e for part in (s.qa[:half], s.qa[half:])
            for e in qa_examples(replace(s, qa=part), tok, images, per_tile, pair_weight, max_len, image_mode)]


def build_examples(recipe: SFTRecipe, samples, tok, model, say: bool = False) -> list[tuple]:
    """(prompt, completion ids) per example, and the ids' loss weights as a third item under `qa_balance`. A
    stage-1 sample whose questions pass `max_seq_len` in one turn becomes several examples (`qa_examples`),
    said on stderr when `say`."""
    images = ImageStore.for_model(model)
    n_img = model.cfg.image_tokens_per_image
    max_len = seq_limit(recipe, model)
    examples = []
    pair_weight = answer_weights(samples, recipe.qa_balance) if recipe.stage == "qa" and recipe.qa_balance else {}
    split = 0
    for s in samples:
        blank = random.Random(f"{recipe.train.seed}:{s.id}").random() < recipe.image_dropout
        if recipe.stage == "qa":
            if s.qa:
                parts = qa_examples(s, tok, images, n_img, pair_weight, max_len, "blank" if blank else "real")
                split += len(parts) > 1
                examples += parts
            continue
        mode = recipe.target
        if mode == "mix":
            if s.cot_mode is None:
                raise ConfigError(
                    f"{recipe.data.train}: sample {s.id} has no 'cot_mode'; target = 'mix' needs the fast-and-slow "
                    "data written by `drive-r1 data fast-slow`"
                )
            mode = s.cot_mode
        prompt = plan_prompt(s, tok, model, images, cot=mode != "none", image_mode="blank" if blank else "real")
        examples.append((prompt, completion_ids(tok, format_target(s, mode, model.cfg.waypoint_decimals))))
    if not examples:
        raise ConfigError(f"{recipe.data.train}: no training examples for stage {recipe.stage!r}")
    if say and split:
        print(f"{recipe.data.train}: the questions of {split} samples pass max_seq_len {max_len} in one turn; they "
              f"are split into shorter turns ({len(examples)} examples of {sum(bool(s.qa) for s in samples)} samples)",
              file=sys.stderr)
    return examples


def fit_length(recipe: SFTRecipe, examples: list[tuple], model, say: bool = True) -> list[tuple]:
    """`cap_examples` at the recipe's max_seq_len (or the model's context), said on stderr when it changed any
    (`say`: rank 0 only under torchrun)."""
    max_len = seq_limit(recipe, model)
    examples, cut, dropped = cap_examples(examples, max_len)
    if not examples:
        raise ConfigError(f"config key 'max_seq_len': every prompt of {recipe.data.train} has {max_len} tokens or "
                          "more; raise it")
    if say and (cut or dropped):
        print(f"{recipe.data.train}: {cut} answers cut to fit max_seq_len {max_len}, {len(dropped)} examples left "
              f"out whose prompt alone reaches it{' (first: sample ' + dropped[0] + ')' if dropped else ''}",
              file=sys.stderr)
    return examples


def run(recipe: SFTRecipe) -> list[dict]:
    require(recipe.out, "out")
    check_out_keeps_init(recipe.out, recipe.model.init)
    samples = read_samples(require(recipe.data.train, "data.train"), check_images=True)
    if recipe.data.limit:
        samples = samples[: recipe.data.limit]
    if recipe.stage == "vision" and recipe.model.freeze_vision:
        raise ConfigError("stage = 'vision' trains the vision encoder; set model.freeze_vision = false")
    val = read_samples(recipe.data.val, check_images=True) if recipe.stage == "vision" and recipe.data.val else []
    env = init_distributed(recipe.train.device, recipe.train.dist_timeout_s)
    check_text_format(recipe.model)
    fresh_tokenizer = not (recipe.model.init or recipe.model.tokenizer)
    corpus = tokenizer_corpus(samples, recipe.model.waypoint_decimals or WAYPOINT_DECIMALS) if fresh_tokenizer else []
    model, tok = build_or_load(recipe.model, corpus)
    model.to(env.device)
    given_out_dir = recipe.train.out_dir  # saved as given: a derived one would pin a copied config to this run
    recipe.train.out_dir = given_out_dir or f"{recipe.out}/train"
    if recipe.stage == "vision":
        if model.cfg.max_tiles > 1:
            raise ConfigError(f"config key 'model.max_tiles': stage 'vision' reads one tile an image, the model has "
                              f"{model.cfg.max_tiles}; set model.max_tiles = 1")
        tasks = detector_tasks(samples)
        if not tasks.questions:
            raise ConfigError(f"{recipe.data.train}: no QA question with a small answer set for stage 'vision'")
        images = ImageStore.for_model(model)
        note_recipe(recipe, given_out_dir, env)  # every check passed: the run writes from here on
        history = vision_train(model, samples, images.pixels, tasks, recipe.train, env, val, recipe.vision_balance,
                               recipe.image_dropout)
    else:
        examples = fit_length(recipe, build_examples(recipe, samples, tok, model, env.is_main), model,
                              env.is_main)
        numbers = None
        if recipe.train.number_loss:  # the waypoints only: the CoT's numbers are labels (grpo_core/numbers.py)
            numbers = NumberTokens.from_vocab(lambda i: tok.decode([i]), tok.vocab_size, tok.token_id(TRAJ_OPEN))
        note_recipe(recipe, given_out_dir, env)  # every check passed: the run writes from here on
        history = sft_train(model, examples, recipe.train, env, pad_id=tok.pad_id, numbers=numbers)
    finish_run(env, model, tok, recipe.out, resolved_toml(recipe, given_out_dir))
    return history


def main(argv: list[str]) -> int:
    recipe = parse_recipe_args("drive-r1 train sft", __doc__.split("\n\n")[0], SFTRecipe, argv)
    history = run(recipe)
    if rank_zero() and history and recipe.stage == "vision":
        last = history[-1]
        seen = (f"; val detector accuracy {100 * last['val/accuracy']:.1f}% (always the most common answer "
                f"{100 * last['val/always_mode']:.1f}%); a blank image's answers against the answer prior: KL "
                f"{last['val/blank_kl']:.3f} nats a question") if "val/accuracy" in last else ""
        print(f"sft vision: {len(history)} steps, loss {history[0]['train/loss']:.3f} -> {last['train/loss']:.3f}, "
              f"train detector accuracy {100 * last['train/accuracy']:.1f}%{seen}; model in {recipe.out}/model")
        for key in sorted(k for k in last if k.startswith("val/accuracy/")):
            q = key[len("val/accuracy/"):]
            print(f"  {100 * last[key]:5.1f}% (always-mode {100 * last['val/always_mode/' + q]:5.1f}%, mean recall "
                  f"{100 * last['val/balanced/' + q]:5.1f}%)  {q}")
    elif rank_zero() and history:
        what = "qa" if recipe.stage == "qa" else f"plan/{recipe.target}"
        print(f"sft {what}: {len(history)} steps, loss {history[0]['train/loss']:.3f} -> "
              f"{history[-1]['train/loss']:.3f}; model in {recipe.out}/model")
    return 0
