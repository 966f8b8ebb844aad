"""One GRPO step: grpo_core against TRL's GRPOTrainer, side by side in one process, on the SAME weights.

The setting of the speed anchor in REFERENCE.md section 6: a random Qwen2 LM (the `small` preset's: hidden 512,
8 layers, vocabulary 2048), 4 prompts x G 6, 128 new tokens for every row (no stop token can end a row early),
beta 0.04 (a frozen reference pass), one optimizer step per generation (mu 1: the ratio is exactly 1), the `grpo`
loss (per-sequence token mean), AdamW at lr 1e-6, gradient clipping at 1.0, fp32. Both engines get the same four
prompt token lists (lengths 200-260) and the same reward, computed from the completion token ids. The LM is text-only
because TRL's GRPOTrainer takes no InternVL model; the vision side of our step is measured in bench.grpo_step.

Each round builds a fresh copy of both from the same initial weights and runs `--steps` measured steps after one
warm-up step, ours first then TRL's; the rounds alternate, and the medians over all measured steps are reported.
A step is the whole optimizer step: sampling, rewards, reference and policy log-probs, backward and AdamW. For
TRL it is timed from the trainer's `on_step_begin` to `on_step_end` callbacks (its generation runs inside the
step). The last line is JSON.

    python -m bench.trl_race [--rounds 2] [--steps 2] [--threads 1] [--new-tokens 128] [--preset small|micro]

Needs the `bench` extra (`make bench-setup`: transformers, trl).
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import statistics
import tempfile
import time

import torch

from bench.generate import DEFAULT_PROMPT_LENS, hf_from_ours, prompts
from grpo_core.config import GRPOConfig
from grpo_core.dist import init_distributed
from grpo_core.grpo import grpo_train
from vlm import VLM, VLMPrompt, preset

PAD_ID, EOS_ID, UNK_ID = 0, 1, 2  # the prompts' ids start at 16, so none of these occurs in them


def mod7_reward(ids: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """[B] the fraction of a row's completion tokens divisible by 7: cheap, and it varies within a group, so every
    advantage is non-zero and both engines do the whole step."""
    m = mask.float()
    return ((ids % 7 == 0).float() * m).sum(1) / m.sum(1).clamp(min=1)


def ours_reward(prompts_, comp, group_size):
    r = mod7_reward(comp.ids, comp.mask)
    return r, {"mod7": r}


def run_ours(model: VLM, ps: list[list[int]], args, env) -> list[float]:
    """Step times (s) of our measured steps, after one warm-up step."""
    cfg = GRPOConfig(
        steps=args.steps + 1, prompts_per_step=len(ps), group_size=args.group, mu=1, max_new_tokens=args.new_tokens,
        beta=0.04, epsilon=0.2, temperature=1.0, loss_type="grpo", lr=1e-6, warmup_steps=0, max_grad_norm=1.0,
        micro_batch_size=len(ps) * args.group, progress=False, device="cpu", seed=0,
    )
    hist = grpo_train(copy.deepcopy(model).train(), [VLMPrompt(p) for p in ps], ours_reward, cfg, env=env)
    for m in hist:
        n = m["completion/length_mean"]
        if n != args.new_tokens:
            raise RuntimeError(f"ours: completions averaged {n} tokens, not {args.new_tokens}")
    return [m["perf/step_s"] for m in hist[1:]]


def word_tokenizer(vocab: int):
    """A transformers fast tokenizer over the words 't16' .. 't{vocab-1}' with id i for 'ti', so that the prompt texts
    TRL tokenizes come out as exactly our prompt ids."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers
    from transformers import PreTrainedTokenizerFast

    special = {PAD_ID: "<pad>", EOS_ID: "<eos>", UNK_ID: "<unk>"}  # not 'tN': added tokens match inside words
    tok = Tokenizer(models.WordLevel({special.get(i, f"t{i}"): i for i in range(vocab)}, unk_token="<unk>"))
    tok.pre_tokenizer = pre_tokenizers.WhitespaceSplit()
    tok.decoder = decoders.WordPiece(prefix="##")  # joins the words with spaces
    return PreTrainedTokenizerFast(tokenizer_object=tok, pad_token="<pad>", eos_token="<eos>", unk_token="<unk>")


def run_trl(hf_model, ps: list[list[int]], args) -> list[float]:
    """Step times (s) of TRL's measured steps, after one warm-up step."""
    from datasets import Dataset
    from transformers import TrainerCallback
    from trl import GRPOConfig as TRLConfig
    from trl import GRPOTrainer

    tok = word_tokenizer(hf_model.config.vocab_size)
    texts = [" ".join(f"t{i}" for i in p) for p in ps]
    for t, p in zip(texts, ps):
        if tok(t)["input_ids"] != p:
            raise RuntimeError("the word tokenizer does not give back the prompt ids")
    lengths: list[int] = []

    def reward(prompts, completions, completion_ids, **kw):
        lengths.extend(len(c) for c in completion_ids)
        ids = torch.nn.utils.rnn.pad_sequence([torch.tensor(c) for c in completion_ids], batch_first=True)
        mask = torch.nn.utils.rnn.pad_sequence([torch.ones(len(c), dtype=torch.bool) for c in completion_ids],
                                               batch_first=True)
        return mod7_reward(ids, mask).tolist()

    marks: list[float] = []

    class Clock(TrainerCallback):
        def on_step_begin(self, a, state, control, **kw):
            marks.append(time.perf_counter())

        def on_step_end(self, a, state, control, **kw):
            marks[-1] = time.perf_counter() - marks[-1]

    with tempfile.TemporaryDirectory() as out:
        hf_model.save_pretrained(f"{out}/model")  # TRL loads its policy and its reference from a path
        targs = TRLConfig(
            output_dir=out, max_steps=args.steps + 1, per_device_train_batch_size=len(ps) * args.group,
            num_generations=args.group, gradient_accumulation_steps=1, steps_per_generation=1, num_iterations=1,
            max_completion_length=args.new_tokens, generation_kwargs={"min_new_tokens": args.new_tokens},
            temperature=1.0, top_p=1.0, top_k=0, beta=0.04, epsilon=0.2, loss_type="grpo", scale_rewards="group",
            learning_rate=1e-6, lr_scheduler_type="constant", warmup_steps=0, max_grad_norm=1.0, weight_decay=0.0,
            use_cpu=True, bf16=False, fp16=False, report_to=[], logging_steps=1, save_strategy="no",
            shuffle_dataset=False, dataloader_num_workers=0, disable_dropout=True, seed=0, log_completions=False,
            model_init_kwargs={"dtype": torch.float32},
            use_bias_correction_kl=False,  # the k3 term as grpo_core's default (kl_ratio_correction = false) has it
        )
        trainer = GRPOTrainer(model=f"{out}/model", reward_funcs=reward, args=targs,
                              train_dataset=Dataset.from_dict({"prompt": texts}), processing_class=tok,
                              callbacks=[Clock()])
        trainer.train()
    if any(n != args.new_tokens for n in lengths):
        raise RuntimeError(f"TRL: completion lengths {sorted(set(lengths))}, not all {args.new_tokens}")
    if len(marks) != args.steps + 1:
        raise RuntimeError(f"TRL ran {len(marks)} steps, not {args.steps + 1}")
    return marks[1:]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=2, help="alternating rounds of (ours, TRL) (default 2)")
    ap.add_argument("--steps", type=int, default=2, help="measured steps per engine per round, after 1 warm-up")
    ap.add_argument("--new-tokens", type=int, default=128)
    ap.add_argument("--group", type=int, default=6)
    ap.add_argument("--prompt-lens", default=DEFAULT_PROMPT_LENS, help="comma-separated prompt lengths")
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads for both engines (default 1)")
    ap.add_argument("--preset", choices=("small", "micro"), default="small",
                    help="the LM's size: small (the anchor's, default) or micro (a quick check that the race runs)")
    args = ap.parse_args(argv)
    try:
        import trl  # noqa: F401
    except ImportError:
        print("bench.trl_race needs trl: run `make bench-setup` (the `bench` extra)")
        return 2
    if args.threads > 0:
        torch.set_num_threads(args.threads)
    env = init_distributed("cpu")
    torch.manual_seed(0)
    cfg = preset(args.preset, text_only=True)
    cfg.pad_token_id = PAD_ID
    model = VLM(cfg).init_weights()
    hf = hf_from_ours(model)
    ps = prompts(cfg.lm.vocab_size, [int(x) for x in args.prompt_lens.split(",")])
    times: dict[str, list[float]] = {"ours": [], "trl": []}
    for r in range(args.rounds):
        for name, fn in (("ours", lambda: run_ours(model, ps, args, env)), ("trl", lambda: run_trl(hf, ps, args))):
            t = fn()
            times[name].extend(t)
            print(f"round {r} {name:<5} step s: {', '.join(f'{x:.2f}' for x in t)}", flush=True)
    med = {k: statistics.median(v) for k, v in times.items()}
    tokens = len(ps) * args.group * args.new_tokens
    print(f"\n| engine | step (s, median of {len(times['ours'])}) | completion tok/s |\n|---|---|---|")
    for k, v in med.items():
        print(f"| {k} | {v:.2f} | {tokens / v:.0f} |")
    import transformers
    import trl

    print(json.dumps({
        "ours_step_s": round(med["ours"], 3), "trl_step_s": round(med["trl"], 3),
        "speedup": round(med["trl"] / med["ours"], 2),
        "ours_runs": [round(x, 3) for x in times["ours"]], "trl_runs": [round(x, 3) for x in times["trl"]],
        "preset": args.preset, "batch": len(ps) * args.group, "new_tokens": args.new_tokens, "prompt_lengths": [len(p) for p in ps],
        "threads": torch.get_num_threads(), "torch": torch.__version__, "trl": trl.__version__,
        "transformers": transformers.__version__, "machine": platform.processor() or platform.machine(),
    }))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
