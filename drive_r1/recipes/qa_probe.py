"""`drive-r1 eval-qa --model DIR --data VAL.jsonl [--out FILE]`: does the stage-1 model look at the images?

The val set's domain QA can only be answered from the images. Each sample's questions are asked together, as in
stage-1 training, once with the real images and once with blank ones, and two things are scored:
  * the teacher-forced NLL of the answer turn (nats per token);
  * greedy answers: the fraction that equal the reference exactly, overall, per domain (element recognition,
    traffic graph, ...) and per question text.
Each is set beside the rate of always giving the question's most common val answer (`always_mode`). That is the
bar a model that reads the images must clear: stage-1 never sees blank images, so its blank-image score can fall
far below it and make a model that only learnt the answer prior look as if it reads. Per question there is also
the mean recall over its answers (`recall`): always one of K answers scores 1/K, so a model that says "no" to
every rare fact cannot hide behind a high exact rate, and one that says its rare facts more often can trade exact
rate for recall. Measured on the tiny demo's
stage-1 model (200 val scenes): the light question 78 % (always-mode 62 %, blank 15 %), but the pedestrian, lead
vehicle, brake-light, blocked-lane and bend questions at or below their always-mode rates.
"""

from __future__ import annotations

import argparse
from collections import Counter, defaultdict

import torch
from tqdm import tqdm

from data.args import non_negative_int
from data.schema import same_file
from drive_r1.recipes.common import (
    DrivePrompt,
    ImageStore,
    check_out_file,
    completion_ids,
    decode_completions,
    model_and_samples,
    qa_answer_text,
    qa_messages,
    split_qa_answers,
    write_json,
)
from grpo_core.rollout import policy_logprobs
from grpo_core.sft import pad_completions
from vlm import SamplingParams, encode_prompt, load_pretrained
from vlm.tokenizer import IM_END


def _norm(text: str | None, end: str = IM_END) -> str:
    """Answer text compared case- and space-insensitively, without the end-of-turn token `end`."""
    return "" if text is None else " ".join(text.replace(end, "").split()).lower()


def mean_recall(hits: dict[str, list[int]]) -> float:
    """Mean over answers of the fraction of that answer's pairs answered exactly: {answer: [0/1 per pair]}."""
    return sum(sum(v) / len(v) for v in hits.values()) / max(len(hits), 1)


def qa_scores(model, tok, samples, image_mode: str, batch_size: int = 32, max_new_tokens: int = 160,
              progress: bool = True) -> dict:
    """{nll, accuracy, by_domain: {domain: accuracy}, by_question: {question: accuracy}, recall: {question: mean
    recall over its answers}, n_pairs} over every QA pair of `samples`."""
    samples = [s for s in samples if s.qa]
    images = ImageStore.for_model(model)
    n_img = model.cfg.image_tokens_per_image
    device = model.output_embedding().device
    params = SamplingParams(max_new_tokens=max_new_tokens, greedy=True, stop_token_ids=(tok.end_of_turn_id,))
    nll, tokens = 0.0, 0
    right: dict[str, list[int]] = defaultdict(list)
    by_q: dict[str, list[int]] = defaultdict(list)
    by_qa: dict[str, dict[str, list[int]]] = defaultdict(lambda: defaultdict(list))
    model.eval()
    bar = tqdm(total=len(samples), desc=f"eval-qa {image_mode}", unit="sample", disable=not progress)
    with torch.no_grad():
        for lo in range(0, len(samples), batch_size):
            chunk = samples[lo : lo + batch_size]
            prompts = [DrivePrompt(encode_prompt(tok, qa_messages(s), images.image_tokens(s, n_img)),
                                   images.pixels(s, image_mode), s) for s in chunk]
            ctx = model.prepare(prompts)
            ids, mask = pad_completions([completion_ids(tok, qa_answer_text(s)) for s in chunk], tok.pad_id, device)
            logp, _ = policy_logprobs(model, ctx, torch.arange(len(chunk), device=device), ids, mask, 1.0, 1024)
            nll -= float(logp.sum())
            tokens += int(mask.sum())
            texts = decode_completions(tok, model.generate(ctx, 1, params))
            for s, text in zip(chunk, texts):
                for qa, got in zip(s.qa, split_qa_answers(text, len(s.qa))):
                    right[qa["domain"]].append(int(_norm(got, tok.template.end) == _norm(qa["a"])))
                    by_q[qa["q"]].append(right[qa["domain"]][-1])
                    by_qa[qa["q"]][_norm(qa["a"])].append(right[qa["domain"]][-1])
            bar.update(len(chunk))
    bar.close()
    every = [x for v in right.values() for x in v]
    return {"n_pairs": len(every), "nll": nll / max(tokens, 1), "accuracy": sum(every) / max(len(every), 1),
            "by_domain": {d: sum(v) / len(v) for d, v in sorted(right.items())},
            "by_question": {q: sum(v) / len(v) for q, v in sorted(by_q.items())},
            "recall": {q: mean_recall(h) for q, h in sorted(by_qa.items())}}


def always_mode(samples) -> tuple[dict[str, float], dict[str, tuple[int, float]]]:
    """The exact-answer rate of a model that always gives each question's most common answer in `samples`.

    ({domain: rate}, {question: (n, rate)}): a question is its exact text, so each phrasing has its own mode. A
    model that ignores the images can reach this rate; only answers above it show that the model looks."""
    answers: dict[str, list[str]] = defaultdict(list)
    domain_of: dict[str, str] = {}
    for s in samples:
        for qa in s.qa:
            answers[qa["q"]].append(_norm(qa["a"]))
            domain_of[qa["q"]] = qa["domain"]
    per_q = {q: (len(a), Counter(a).most_common(1)[0][1] / len(a)) for q, a in sorted(answers.items())}
    hits: dict[str, list[float]] = defaultdict(list)
    for q, (n, rate) in per_q.items():
        hits[domain_of[q]] += [rate] * n
    return {d: sum(v) / len(v) for d, v in sorted(hits.items())}, per_q


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 eval-qa", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="checkpoint directory (e.g. the stage-1 model)")
    ap.add_argument("--data", required=True, help="planning samples JSONL with qa (the val set)")
    ap.add_argument("--out", help="write the result as JSON here")
    ap.add_argument("--limit", type=non_negative_int, default=0, help="score only the first N samples (0 = all)")
    ap.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    args = ap.parse_args(argv)
    if args.out:
        check_out_file(args.out)
        if same_file(args.out, args.data):
            raise ValueError(f"--out {args.out}: is the --data file (the input is never overwritten)")
    samples = model_and_samples(args.model, args.data, args.limit)
    if not any(s.qa for s in samples):
        raise ValueError(f"{args.data}: no QA pairs in its {'first ' * bool(args.limit)}{len(samples)} samples "
                         "(eval-qa needs samples with qa, e.g. the val set)")
    model, tok = load_pretrained(args.model)
    image = qa_scores(model, tok, samples, "real", progress=not args.no_progress)
    blank = qa_scores(model, tok, samples, "blank", progress=not args.no_progress)
    mode_domain, mode_q = always_mode([s for s in samples if s.qa])
    result = {"n_pairs": image["n_pairs"], "nll_image": image["nll"], "nll_blank": blank["nll"],
              "accuracy_image": image["accuracy"], "accuracy_blank": blank["accuracy"],
              "by_domain": {d: {"image": a, "blank": blank["by_domain"].get(d, 0.0), "always_mode": mode_domain[d]}
                            for d, a in image["by_domain"].items()},
              "by_question": {q: {"n": mode_q[q][0], "image": a, "blank": blank["by_question"].get(q, 0.0),
                                  "always_mode": mode_q[q][1], "recall_image": image["recall"][q],
                                  "recall_blank": blank["recall"].get(q, 0.0)}
                        for q, a in image["by_question"].items()}}
    if args.out:
        write_json(args.out, result)
    print(f"stage-1 QA over {result['n_pairs']} val pairs: exact answers {100 * result['accuracy_image']:.1f}% with "
          f"the images, {100 * result['accuracy_blank']:.1f}% with blank images; answer NLL "
          f"{result['nll_image']:.3f} vs {result['nll_blank']:.3f} nats/token")
    print("exact answers with the images / blank images / always the most common answer:")
    for d, r in result["by_domain"].items():
        print(f"  {d}: {100 * r['image']:.1f}% / {100 * r['blank']:.1f}% / {100 * r['always_mode']:.1f}%")
    common = sorted(result["by_question"].items(), key=lambda kv: -kv[1]["n"])[:40]
    print("  per question (n >= 10), the same three, then the mean recall over its answers with the images:")
    for q, r in sorted(kv for kv in common if kv[1]["n"] >= 10):  # free-text sets (DriveLM) ask most things once
        print(f"    {q} (n={r['n']}): {100 * r['image']:.1f}% / {100 * r['blank']:.1f}% / {100 * r['always_mode']:.1f}%"
              f"; recall {100 * r['recall_image']:.1f}%")
    return 0
