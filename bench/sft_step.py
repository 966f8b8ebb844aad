"""SFT step time on the `tiny` VLM preset (random weights), with the prompts' shared opening tokens run once per
batch (`VLM.shared_prefix_min`, the default) against every prompt running them itself.

Each case copies the shape of one step of the CPU demo (`configs/tiny-vision`, measured on its real prompts): the
shared system turn, the mean prompt and completion lengths, the batch size, two 112 px images of 16 tokens each,
the ViT frozen. Prompt and completion lengths vary by a few tokens around the mean, as real ones do. The two
settings take turns step by step (`grpo_core.sft.sft_train`, one step per call) on one model and the same batch,
so machine noise falls on both; medians of its own step times and their ratio are reported, and the last line is
JSON.

    python -m bench.sft_step [--case all|stage1|probe|long] [--steps 12] [--threads 2] [--bf16]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics

import torch

from grpo_core.config import SFTConfig
from grpo_core.sft import sft_train
from vlm import VLM, VLMPrompt, preset

IMG_ID, PAD_ID = 3, 0
# name: (shared opening tokens, mean prompt length, mean completion length, batch size), from the demo's prompts
CASES = {
    "stage1": (55, 181, 91, 16),  # stage-1 QA
    "probe": (32, 228, 58, 8),  # the no-CoT probe
    "long": (41, 237, 171, 8),  # stage-2, long CoT
}


def make_batch(model: VLM, case: str, g: torch.Generator) -> tuple[list[VLMPrompt], list[list[int]]]:
    shared, prompt_len, comp_len, batch = CASES[case]
    n_img = model.cfg.image_tokens_per_image
    size = model.cfg.vision.image_size
    vocab = model.cfg.lm.vocab_size
    head = torch.randint(16, vocab, (shared,), generator=torch.Generator().manual_seed(0)).tolist()
    prompts, comps = [], []
    for _ in range(batch):
        rest = prompt_len + int(torch.randint(-6, 7, (1,), generator=g)) - shared - 2 * n_img
        text = torch.randint(16, vocab, (rest,), generator=g).tolist()
        prompts.append(VLMPrompt([*head, *([IMG_ID] * n_img), 5, *([IMG_ID] * n_img), *text],
                                 torch.randn(2, 3, size, size, generator=g)))
        n = comp_len + int(torch.randint(-6, 7, (1,), generator=g))
        comps.append(torch.randint(16, vocab, (n,), generator=g).tolist())
    return prompts, comps


def run_case(case: str, steps: int, bf16: bool) -> dict:
    """One `grpo_core.sft.sft_train` step per call on one model, the two settings taking turns on the same batch
    (the call's seed picks it from a pool of four); the first turn warms up and is not counted. The time is
    sft_train's own `perf/step_s`."""
    torch.manual_seed(0)
    cfg = preset("tiny")
    cfg.img_context_token_id, cfg.pad_token_id = IMG_ID, PAD_ID
    model = VLM(cfg).init_weights()
    model.vision_model.requires_grad_(False)
    model.mlp1.requires_grad_(False)
    g = torch.Generator().manual_seed(1)
    examples = []
    for _ in range(4):
        examples += list(zip(*make_batch(model, case, g)))
    batch = CASES[case][3]
    default = model.shared_prefix_min
    times: dict[str, list[float]] = {"shared": [], "unshared": []}
    for turn in range(steps + 1):
        train = SFTConfig(steps=1, batch_size=batch, micro_batch_size=batch, lr=1e-4, warmup_steps=0, bf16=bf16,
                          progress=False, seed=turn)
        for name, k in (("shared", default), ("unshared", 0)):
            model.shared_prefix_min = k
            (row,) = sft_train(model, examples, train, pad_id=PAD_ID)
            if turn:
                times[name].append(row["perf/step_s"])
    model.shared_prefix_min = default
    shared, unshared = statistics.median(times["shared"]), statistics.median(times["unshared"])
    return {"case": case, "shape": dict(zip(("shared_tokens", "prompt", "completion", "batch"), CASES[case])),
            "shared_s": shared, "unshared_s": unshared, "speedup": unshared / shared}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case", choices=["all", *CASES], default="all", help="which demo step's shape to time")
    ap.add_argument("--steps", type=int, default=12, help="measured steps per setting (after 1 warm-up)")
    ap.add_argument("--threads", type=int, default=2, help="torch CPU threads")
    ap.add_argument("--bf16", action="store_true", help="autocast to bf16 (falls back to fp32 where not native)")
    args = ap.parse_args(argv)
    if args.steps < 1:
        raise SystemExit("bench.sft_step: --steps must be at least 1")
    torch.set_num_threads(args.threads)
    cases = list(CASES) if args.case == "all" else [args.case]
    print(f"# sft step, tiny preset, {args.threads} threads, {'bf16' if args.bf16 else 'fp32'}, "
          f"{platform.processor() or platform.machine()}, torch {torch.__version__}")
    print("| case | shared / prompt / completion tokens, batch | shared prefix (s) | unshared (s) | speedup |")
    print("|---|---|---|---|---|")
    results = []
    for case in cases:
        r = run_case(case, args.steps, args.bf16)
        s = r["shape"]
        print(f"| {case} | {s['shared_tokens']} / {s['prompt']} / {s['completion']}, {s['batch']} | "
              f"{r['shared_s']:.3f} | {r['unshared_s']:.3f} | {r['speedup']:.2f}x |", flush=True)
        results.append(r)
    print(json.dumps({"bench": "sft_step", "threads": args.threads, "bf16": args.bf16, "results": results}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
