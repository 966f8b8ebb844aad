"""`drive-r1 eval-qa --model DIR --data VAL.jsonl [--out FILE]`: does the stage-1 model look at the images?

The val set's domain QA can only be answered from the images. Each sample's questions are asked together, as in
stage-1 training, once with the real images and once with blank ones, and two things are scored:
  * the teacher-forced NLL of the answer turn (nats per token);
  * greedy answers: the fraction that equal the reference exactly, overall and per domain (element recognition,
    traffic graph, ...); the blank-image score is what the question text alone gives.
A model that reads the images answers clearly better with them.
"""

from __future__ import annotations

import argparse
from collections import defaultdict

import torch
from tqdm import tqdm

from drive_r1.recipes.common import (
    DrivePrompt,
    ImageStore,
    completion_ids,
    image_size_of,
    model_and_samples,
    qa_answer_text,
    qa_messages,
    split_qa_answers,
    write_json,
)
from drive_r1.recipes.grpo import decode_completions
from grpo_core.rollout import policy_logprobs
from grpo_core.sft import pad_completions
from vlm import SamplingParams, encode_prompt, load_pretrained
from vlm.tokenizer import IM_END


def _norm(text: str | None) -> str:
    return "" if text is None else " ".join(text.replace(IM_END, "").split()).lower()


def qa_scores(model, tok, samples, image_mode: str, batch_size: int = 32, max_new_tokens: int = 160,
              progress: bool = True) -> dict:
    """{nll, accuracy, by_domain: {domain: accuracy}, n_pairs} over every QA pair of `samples`."""
    samples = [s for s in samples if s.qa]
    images = ImageStore(image_size_of(model))
    n_img = model.cfg.image_tokens_per_image
    device = model.output_embedding().device
    params = SamplingParams(max_new_tokens=max_new_tokens, greedy=True, stop_token_ids=(tok.token_id(IM_END),))
    nll, tokens = 0.0, 0
    right: dict[str, list[int]] = defaultdict(list)
    model.eval()
    bar = tqdm(total=len(samples), desc=f"eval-qa {image_mode}", unit="sample", disable=not progress)
    with torch.no_grad():
        for lo in range(0, len(samples), batch_size):
            chunk = samples[lo : lo + batch_size]
            prompts = [DrivePrompt(encode_prompt(tok, qa_messages(s), n_img), images.pixels(s, image_mode), s)
                       for s in chunk]
            ctx = model.prepare(prompts)
            ids, mask = pad_completions([completion_ids(tok, qa_answer_text(s)) for s in chunk], tok.pad_id, device)
            logp, _ = policy_logprobs(model, ctx, torch.arange(len(chunk), device=device), ids, mask, 1.0, 1024)
            nll -= float(logp.sum())
            tokens += int(mask.sum())
            texts = decode_completions(tok, model.generate(ctx, 1, params))
            for s, text in zip(chunk, texts):
                for qa, got in zip(s.qa, split_qa_answers(text, len(s.qa))):
                    right[qa["domain"]].append(int(_norm(got) == _norm(qa["a"])))
            bar.update(len(chunk))
    bar.close()
    every = [x for v in right.values() for x in v]
    return {"n_pairs": len(every), "nll": nll / max(tokens, 1), "accuracy": sum(every) / max(len(every), 1),
            "by_domain": {d: sum(v) / len(v) for d, v in sorted(right.items())}}


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 eval-qa", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="checkpoint directory (e.g. the stage-1 model)")
    ap.add_argument("--data", required=True, help="planning samples JSONL with qa (the val set)")
    ap.add_argument("--out", help="write the result as JSON here")
    ap.add_argument("--limit", type=int, default=0, help="score only the first N samples (0 = all)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    args = ap.parse_args(argv)
    samples = model_and_samples(args.model, args.data, args.limit)
    model, tok = load_pretrained(args.model)
    image = qa_scores(model, tok, samples, "real", progress=not args.no_progress)
    blank = qa_scores(model, tok, samples, "blank", progress=not args.no_progress)
    result = {"n_pairs": image["n_pairs"], "nll_image": image["nll"], "nll_blank": blank["nll"],
              "accuracy_image": image["accuracy"], "accuracy_blank": blank["accuracy"],
              "by_domain": {d: {"image": a, "blank": blank["by_domain"].get(d, 0.0)}
                            for d, a in image["by_domain"].items()}}
    if args.out:
        write_json(args.out, result)
    print(f"stage-1 QA over {result['n_pairs']} val pairs: exact answers {100 * result['accuracy_image']:.1f}% with "
          f"the images, {100 * result['accuracy_blank']:.1f}% with blank images; answer NLL "
          f"{result['nll_image']:.3f} vs {result['nll_blank']:.3f} nats/token")
    for d, r in result["by_domain"].items():
        print(f"  {d}: {100 * r['image']:.1f}% vs {100 * r['blank']:.1f}%")
    return 0
