"""`drive-r1 eval --model DIR --data VAL.jsonl [--no-image | --both] [--protocol stp3|uniad] [--out DIR]`.

Generates greedily on the samples, writes the predictions JSONL (the input of `drive-r1 score`), and prints the
paper-layout table. `--no-image` removes the visual information: by default each camera image is replaced by a
blank one (the ImageNet-mean colour, 0 after normalisation), so the prompt keeps its form and only what the
images show is gone; `--image-mode drop` removes the image tokens instead. `--both` runs with and without images
and reports the visual-grounding gap (no-image minus image, for L2 Avg and collision Avg). For a CoT model it
also reports how often the reasoning names the reference's cue (`reasoning_accuracy`) and states each fact of
the reference's opening fact line (`fact_accuracy`), beside what a blind model would score.
"""

from __future__ import annotations

import argparse
import json
import time
from collections import Counter, defaultdict
from pathlib import Path
from typing import Sequence

import tomllib
import torch
from tqdm import tqdm

from data.args import non_negative_int, positive_int
from data.cot import FACT_KEYS, parse_decision, parse_fact_line
from data.schema import PlanningSample, write_jsonl
from data.text import TRAJ_OPEN, format_target
from drive_r1.recipes.common import (
    IMAGE_MODES,
    ImageStore,
    check_out_dir,
    decode_completions,
    model_and_samples,
    plan_prompt,
    rank_zero,
    stop_token_ids,
    tokenizer_grammar,
    write_json,
)
from drive_r1.recipes.qa_probe import mean_recall
from grpo_core.dist import DistEnv, barrier, init_distributed, shutdown
from grpo_core.train_common import autocast
from rewards import RewardConfig, reference_decisions
from rewards.cli import markdown_table, score_predictions
from rewards.parse import parse_output
from vlm import VLM, SamplingParams, Tokenizer, load_pretrained


def run_cot_setting(model_dir: str | Path) -> bool | None:
    """Whether the run that wrote `model_dir` trained with CoT targets, as its config.toml says; None when it does
    not say (no config.toml beside the model, or one without `target` / `cot`)."""
    cfg = Path(model_dir).parent / "config.toml"
    if cfg.is_file():
        try:
            recipe = tomllib.loads(cfg.read_text(encoding="utf-8"))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
            raise ValueError(f"{cfg}: the model's run config is not valid TOML ({e})") from None
        if "target" in recipe:
            return recipe["target"] != "none"
        if "cot" in recipe:
            return bool(recipe["cot"])
    return None


def model_uses_cot(model_dir: str | Path) -> bool:
    """A model trained with trajectory-only targets is prompted without CoT. The run's config.toml says which."""
    setting = run_cot_setting(model_dir)
    return True if setting is None else setting


NUMBER_MODES = ("argmax", "median")
GIVEN_COT = ("short", "long")


def given_cot_prefix(sample: PlanningSample, mode: str) -> str:
    """The reference answer of `mode` up to and including `<trajectory>`: what `--given-cot` writes for the model."""
    target = format_target(sample, mode)  # raises, naming the sample, when it has no CoT of this mode
    return target[: target.index(TRAJ_OPEN) + len(TRAJ_OPEN)]


def generate_predictions(
    model: VLM,
    tok: Tokenizer,
    samples: Sequence[PlanningSample],
    cot: bool,
    image_mode: str = "real",
    batch_size: int = 32,
    max_new_tokens: int = 256,
    env: DistEnv | None = None,
    desc: str = "eval",
    bf16: bool = False,
    numbers: str = "argmax",
    given_cot: str | None = None,
    constrain: bool = False,
    progress: bool = True,
) -> list[dict]:
    """Greedy completions as [{id, text}] in sample order. Under torchrun each rank generates a shard.

    given_cot: "short" or "long" writes each sample's reference CoT of that mode into the answer (teacher-forced,
    up to and including `<trajectory>`), and the model writes only the waypoints. The text returned starts with
    that prefix, so it scores like a generated answer. It measures the plan a model would write if its reasoning
    were right: reasoning errors and number-writing errors apart.

    bf16: run the model under bfloat16 autocast (about 2x faster on CPUs with AMX; greedy choices can differ
    from fp32 where two tokens are nearly tied).
    numbers: "argmax" is plain greedy (the paper's decoding); "median" writes each number token as the one nearest
    the median of the model's distribution over number tokens (`vlm.sampler.median_number_tokens`). Measured on
    the tiny demo's models (200 val samples, ST-P3 L2 Avg, argmax -> median): no-CoT 1.28 -> 1.20 m, short CoT
    1.32 -> 1.25 m, CoT + GRPO 1.39 -> 1.31 m, but fast-and-slow 1.57 -> 1.71 m: x errors fell at every waypoint
    and y errors doubled. Token by token, the median of a lateral offset's fraction is pulled from a peak at "00"
    towards 50 hundredths, so it is not the default.
    constrain: decode the `<trajectory>` block under its grammar (`vlm.grammar`), so that every answer that reaches
    `<trajectory>` within `max_new_tokens` writes six well-formed waypoints. Not the paper's decoding: it turns
    syntax failures into plans, which are then scored."""
    if numbers not in NUMBER_MODES:
        raise ValueError(f"numbers must be one of {list(NUMBER_MODES)} (got {numbers!r})")
    if batch_size < 1:
        raise ValueError(f"batch_size must be >= 1 (got {batch_size})")
    if given_cot is not None and (given_cot not in GIVEN_COT or not cot):
        raise ValueError(f"given_cot must be one of {list(GIVEN_COT)}, for a CoT model (got {given_cot!r})")
    if given_cot is not None and model.position_jump is not None:
        raise ValueError("--given-cot writes the CoT into the prompt, so a model trained with "
                         "model.trajectory_position >= 0 would see its waypoints at other positions than in training")
    if constrain and given_cot is not None:
        raise ValueError("constrain and given_cot do not go together: the given prefix already opens the trajectory")
    rank, world = (env.rank, env.world_size) if env is not None else (0, 1)
    mine = list(range(rank, len(samples), world))
    images = ImageStore.for_model(model)
    device = model.output_embedding().device
    # on the device once, not once per batch
    grammar = tokenizer_grammar(tok, model.cfg.waypoint_decimals).to(device) if constrain else None
    params = SamplingParams(max_new_tokens=max_new_tokens, greedy=True, stop_token_ids=stop_token_ids(tok),
                            number_values=tok.number_values() if numbers == "median" else None, grammar=grammar)
    out: dict[int, str] = {}
    model.eval()
    bar = tqdm(total=len(mine), desc=desc, unit="sample", disable=rank != 0 or not progress, leave=False)
    with torch.no_grad(), autocast(device, bf16):
        batches = [mine[lo : lo + batch_size] for lo in range(0, len(mine), batch_size)]
        coming = [plan_prompt(samples[i], tok, model, images, cot, image_mode) for i in batches[0]] if batches else []
        for k, idx in enumerate(batches):
            prompts = coming
            prefixes = [""] * len(idx)
            if given_cot is not None:
                prefixes = [given_cot_prefix(samples[i], given_cot) for i in idx]
                for p, pre in zip(prompts, prefixes):
                    p.input_ids = list(p.input_ids) + tok.encode(pre)
            ctx = model.prepare(prompts)
            coming = [plan_prompt(samples[i], tok, model, images, cot, image_mode)
                      for i in (batches[k + 1] if k + 1 < len(batches) else [])]
            model.prefetch(coming)  # the next batch's images load while this one generates
            comp = model.generate(ctx, 1, params)
            for i, pre, text in zip(idx, prefixes, decode_completions(tok, comp)):
                out[i] = pre + text
            bar.update(len(idx))
    bar.close()
    if world > 1:
        gathered: list[dict[int, str]] = [{} for _ in range(world)]
        torch.distributed.all_gather_object(gathered, out)
        out = {k: v for part in gathered for k, v in part.items()}
    return [{"id": samples[i].id, "text": out[i]} for i in range(len(samples))]


def evaluate(
    model_dir: str,
    data: str,
    out: str | None,
    variants: Sequence[str],
    protocol: str = "stp3",
    collision: str = "grid",
    image_mode: str = "blank",
    batch_size: int = 32,
    max_new_tokens: int = 256,
    limit: int = 0,
    cot: bool | None = None,
    bf16: bool = False,
    numbers: str = "argmax",
    given_cot: str | None = None,
    constrain: bool = False,
) -> dict[str, dict]:
    """{variant: score dict} for variants in {'image', 'no_image'}; predictions and scores written under `out`.
    Bad arguments (an --out that cannot be written, --given-cot on a no-CoT model, no samples) fail before the
    model loads."""
    if out:
        check_out_dir(out)
    samples = model_and_samples(model_dir, data, limit)  # an empty file is refused there
    cot = model_uses_cot(model_dir) if cot is None else cot
    if given_cot is not None and not cot:
        raise ValueError(f"--given-cot needs a CoT model, and --model {model_dir} is a no-CoT one (its run's "
                         "config.toml trains without CoT)")
    env = init_distributed("auto")
    model, tok = load_pretrained(model_dir, device=env.device)
    results, written = {}, {}
    for variant in variants:
        t0 = time.perf_counter()
        mode = "real" if variant == "image" else image_mode
        preds = generate_predictions(model, tok, samples, cot, mode, batch_size, max_new_tokens, env, f"eval {variant}",
                                     bf16, numbers, given_cot, constrain)
        reward_cfg = RewardConfig(require_think=cot)  # a no-CoT model's format is the trajectory alone
        results[variant] = score_predictions(samples, preds, protocol, collision, reward_cfg)
        reasoning = reasoning_accuracy(samples, preds) if cot else None
        if reasoning is not None:
            results[variant]["reasoning"] = reasoning
        facts = fact_accuracy(samples, preds) if cot else None
        if facts is not None:
            results[variant]["facts"] = facts
        results[variant]["seconds"] = time.perf_counter() - t0
        written[variant] = preds
    if len(results) == 2:
        results["gap"] = grounding_gap(results["image"], results["no_image"])
    if out and env.is_main:  # all at the end: an eval killed midway leaves the last run's files as they were
        for variant, preds in written.items():
            write_jsonl(Path(out) / f"predictions_{variant}.jsonl", preds)
        write_json(Path(out) / "scores.json", results)
    barrier(env, "eval end")  # no rank tears the process group down while another still uses it
    shutdown()
    return results


def reasoning_accuracy(samples: Sequence[PlanningSample], preds: Sequence[dict]) -> dict | None:
    """How often a CoT's decision sentence names the reference's cue, and also its action.

    {n, cue, decision, said}: n counts the samples whose reference CoT has a decision sentence in the built-in
    world's grammar (`data.cot.parse_decision`); cue is the share of those whose prediction names the same cue with
    the same facts ("the light ahead is red" and "a red light is ahead" are the same cue), decision the share that
    also names the same action ("slow to a stop"). said: {reference cue family: {predicted family: count}}, slots
    aside ("none" where the prediction has no decision sentence), which shows what a model says when it cannot see
    the cue. None when no reference parses (DriveLM text, say). It tells reasoning errors from planning errors: a
    plan from the wrong cue is wrong for a reason L2 does not show."""
    text = {p["id"]: p["text"] for p in preds}
    n = cue = decision = 0
    said: dict[str, dict[str, int]] = {}
    for s, ref in zip(samples, reference_decisions(samples)):
        if ref is None:
            continue
        n += 1
        got = parse_decision(text.get(s.id, ""))
        row = said.setdefault(ref[0][0], {})
        fam = "none" if got is None else got[0][0]
        row[fam] = row.get(fam, 0) + 1
        if got is not None and got[0] == ref[0]:
            cue += 1
            decision += got[1] == ref[1]
    if n == 0:
        return None
    said = {f: dict(sorted(row.items(), key=lambda kv: (-kv[1], kv[0]))) for f, row in sorted(said.items())}
    return {"n": n, "cue": cue / n, "decision": decision / n, "said": said}


def fact_accuracy(samples: Sequence[PlanningSample], preds: Sequence[dict]) -> dict | None:
    """How often a CoT's opening fact line states each reference fact, against what a blind model would score.

    {n, whole, by_key: {key: {exact, always_mode, recall, values}}}. n counts the samples whose reference CoT opens
    with a fact line (`data.cot.parse_fact_line`); whole is the share whose predicted line is the reference's,
    clause for clause. Per key ("Light", "Pedestrian", ...): exact, the share whose prediction has that clause with
    the reference's value (found by key, so a dropped clause costs only itself); always_mode, the share a model
    that always writes the most common reference value gets; recall, the mean over the reference values of the
    share of their samples stated exactly; values, how many reference values there are. A model blind to the fact
    scores at most always_mode and 1 / values, so a CoT above both states what the image shows. None when no
    reference has a fact line (DriveLM text, say)."""
    text = {p["id"]: p["text"] for p in preds}
    n = whole = 0
    hits: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))  # key -> ref value -> [0/1]
    for s in samples:
        ref = parse_fact_line((s.cot or {}).get("short", ""))
        if not ref:
            continue
        n += 1
        got = parse_fact_line(parse_output(text.get(s.id, "")).think or "")  # as the facts reward reads it
        whole += got == ref
        stated = dict(reversed(got))  # the first clause of each key
        for key, value in ref:
            hits[key][value].append(int(stated.get(key) == value))
    if n == 0:
        return None
    by_key = {}
    for key in [k for k in FACT_KEYS if k in hits] + sorted(set(hits) - set(FACT_KEYS)):
        values = hits[key]
        total = sum(len(v) for v in values.values())
        by_key[key] = {"exact": sum(sum(v) for v in values.values()) / total,
                       "always_mode": Counter({v: len(h) for v, h in values.items()}).most_common(1)[0][1] / total,
                       "recall": mean_recall(values), "values": len(values)}
    return {"n": n, "whole": whole / n, "by_key": by_key}


def grounding_gap(with_image: dict, without: dict) -> dict[str, float | None]:
    """No-image minus image for L2 Avg (m) and collision Avg (%): how much the model relies on what it sees."""
    def diff(key: str) -> float | None:
        a, b = with_image[key]["avg"], without[key]["avg"]
        return None if a is None or b is None else b - a

    return {"l2_avg": diff("l2"), "collision_avg": diff("collision")}


def _signed(v: float | None) -> str:
    return "n/a" if v is None else f"{v:+.3f}"


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="checkpoint directory (a run's model/)")
    ap.add_argument("--data", required=True, help="planning samples JSONL (the val set)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--no-image", action="store_true", help="evaluate with the images removed")
    g.add_argument("--both", action="store_true", help="evaluate with and without images; report the gap")
    ap.add_argument("--image-mode", choices=[m for m in IMAGE_MODES if m != "real"], default="blank",
                    help="how images are removed: blank images (default) or no image tokens")
    ap.add_argument("--protocol", choices=["stp3", "uniad"], default="stp3",
                    help="L2 / collision protocol: stp3 (cumulative, the paper's; default) or uniad (per step)")
    ap.add_argument("--collision", choices=["grid", "polygon"], default="grid",
                    help="collision check: grid (ST-P3's 0.5 m occupancy raster; default) or polygon (exact boxes)")
    ap.add_argument("--out", help="directory for predictions_*.jsonl and scores.json")
    ap.add_argument("--batch-size", type=positive_int, default=32,
                    help="prompts per generation batch, >= 1 (default 32)")
    ap.add_argument("--max-new-tokens", type=positive_int, default=256,
                    help="answer tokens at most, >= 1; an answer cut off is a parse failure (default 256)")
    ap.add_argument("--limit", type=non_negative_int, default=0, help="evaluate only the first N samples (0 = all)")
    ap.add_argument("--bf16", action="store_true", help="generate under bfloat16 autocast")
    ap.add_argument("--numbers", choices=NUMBER_MODES, default="argmax",
                    help="how greedy decoding writes number tokens: plain argmax (default), or the median of the "
                         "model's distribution over number tokens (lower x errors, higher y errors; see "
                         "generate_predictions)")
    ap.add_argument("--given-cot", choices=GIVEN_COT,
                    help="write each sample's reference CoT of this mode into the answer and let the model write only "
                         "the waypoints: the plan it would make if its reasoning were right (CoT models only)")
    ap.add_argument("--constrain-trajectory", action="store_true",
                    help="decode the <trajectory> block under its grammar, so that it always parses (not the paper's "
                         "decoding; the reasoning before it stays free)")
    ap.add_argument("--json", action="store_true", help="print the scores as one JSON object on the last line")
    args = ap.parse_args(argv)
    if args.constrain_trajectory and args.given_cot:
        ap.error("--constrain-trajectory and --given-cot do not go together")
    variants = ["image", "no_image"] if args.both else (["no_image"] if args.no_image else ["image"])
    results = evaluate(args.model, args.data, args.out, variants, args.protocol, args.collision, args.image_mode,
                       args.batch_size, args.max_new_tokens, args.limit, bf16=args.bf16, numbers=args.numbers,
                       given_cot=args.given_cot, constrain=args.constrain_trajectory)
    if not rank_zero():
        return 0
    for v in variants:
        r = results[v]
        print(f"\n{v} ({r['n']} samples, {r['parse_failures']} parse failures, {args.protocol}):")
        print(markdown_table(r, args.collision))
        if "reasoning" in r:
            print(f"reasoning ({r['reasoning']['n']} samples): the CoT names the reference's cue in "
                  f"{100 * r['reasoning']['cue']:.1f}%, its cue and action in {100 * r['reasoning']['decision']:.1f}%")
        if "facts" in r:
            f = r["facts"]
            print(f"facts ({f['n']} samples): the CoT's fact line is the reference's in {100 * f['whole']:.1f}%; "
                  "by clause, exact (always the most common value; mean recall over values): "
                  + ", ".join(f"{k} {100 * c['exact']:.1f}% ({100 * c['always_mode']:.1f}%; {100 * c['recall']:.1f}%)"
                              for k, c in f["by_key"].items()))
    if "gap" in results:
        gap = results["gap"]
        print(f"\nvisual-grounding gap (no-image minus image): L2 avg {_signed(gap['l2_avg'])} m, "
              f"collision avg {_signed(gap['collision_avg'])} %")
    if args.json:
        print(json.dumps(results))
    return 0
