"""`drive-r1 eval-qa --model DIR --data VAL.jsonl [--out FILE]`: does the stage-1 model look at the images?

The val set's domain QA can only be answered from the images. This scores the teacher-forced answer NLL (nats per
answer token) once with the real images and once with blank ones. A model that reads the images has a clearly
lower NLL with them; one that answers from the question alone scores the same either way.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from data.schema import read_samples
from drive_r1.recipes.common import (
    DrivePrompt,
    ImageStore,
    completion_ids,
    image_size_of,
    qa_messages,
    write_json,
)
from grpo_core.rollout import policy_logprobs
from grpo_core.sft import pad_completions
from vlm import encode_prompt, load_pretrained


def qa_nll(model, tok, samples, image_mode: str, batch_size: int = 64) -> float:
    """Mean NLL per answer token over every QA pair of `samples`."""
    images = ImageStore(image_size_of(model))
    n_img = model.cfg.image_tokens_per_image
    pairs = [(s, qa) for s in samples for qa in s.qa]
    total, tokens = 0.0, 0
    device = model.output_embedding().device
    model.eval()
    with torch.no_grad():
        for lo in range(0, len(pairs), batch_size):
            chunk = pairs[lo : lo + batch_size]
            prompts = [DrivePrompt(encode_prompt(tok, qa_messages(s, qa["q"]), n_img), images.pixels(s, image_mode), s)
                       for s, qa in chunk]
            ids, mask = pad_completions([completion_ids(tok, qa["a"]) for _, qa in chunk], tok.pad_id, device)
            ctx = model.prepare(prompts)
            logp, _ = policy_logprobs(model, ctx, torch.arange(len(chunk), device=device), ids, mask, 1.0, 1024)
            total -= float(logp.sum())
            tokens += int(mask.sum())
    return total / max(tokens, 1)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 eval-qa", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="checkpoint directory (e.g. the stage-1 model)")
    ap.add_argument("--data", required=True, help="planning samples JSONL with qa (the val set)")
    ap.add_argument("--out", help="write the result as JSON here")
    args = ap.parse_args(argv)
    if not Path(args.model).is_dir():
        raise FileNotFoundError(f"{args.model}: no such model directory")
    samples = read_samples(args.data, check_images=True)
    model, tok = load_pretrained(args.model)
    result = {"n_pairs": sum(len(s.qa) for s in samples), "nll_image": qa_nll(model, tok, samples, "real"),
              "nll_blank": qa_nll(model, tok, samples, "blank")}
    if args.out:
        write_json(args.out, result)
    print(f"stage-1 QA answer NLL over {result['n_pairs']} val pairs: {result['nll_image']:.3f} nats/token with the "
          f"images, {result['nll_blank']:.3f} with blank images")
    return 0
