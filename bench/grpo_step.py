"""Time split of one GRPO step of grpo_core on the `small` VLM preset (random weights).

The setting of the speed anchor in REFERENCE.md section 6: 4 prompts x G 6, 128 new tokens (no stop tokens, so
every row runs to the end), beta 0.04, mu 1, fp32. Prompts are about 200-260 tokens, 3 camera images each (16
image tokens per 112 px image). Phases, from grpo_core's own perf/ metrics: rollout (prepare + vision +
sampling + rewards), old/ref log-probs (no grad), train forward/backward, optimizer (all-reduce + clip + AdamW).
The median over `--steps` measured steps after one warm-up step is reported; the last line is JSON.

    python -m bench.grpo_step [--steps 3] [--mu 1] [--bf16] [--micro-batch 8] [--threads 1] [--device auto]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import platform
import statistics

import torch

from grpo_core.config import GRPOConfig
from grpo_core.dist import init_distributed
from grpo_core.grpo import grpo_train
from vlm import VLM, VLMPrompt, preset

PHASES = ("perf/rollout_s", "perf/old_ref_logp_s", "perf/train_fwd_bwd_s", "perf/optimizer_s", "perf/step_s")
IMG_ID = 3


def make_prompts(model: VLM, lengths: list[int], images: int, seed: int = 0) -> list[VLMPrompt]:
    g = torch.Generator().manual_seed(seed)
    n_img = model.cfg.image_tokens_per_image
    size = model.cfg.vision.image_size
    out = []
    for n in lengths:
        text = torch.randint(16, model.cfg.lm.vocab_size, (n - images * n_img,), generator=g).tolist()
        ids = [*([IMG_ID] * (images * n_img)), *text]
        out.append(VLMPrompt(ids, torch.randn(images, 3, size, size, generator=g)))
    return out


def reward_fn(prompts, comp, group_size):
    # cheap and varied, so advantages are non-zero and every phase does real work
    m = comp.mask.float()
    r = ((comp.ids % 7 == 0).float() * m).sum(1) / m.sum(1).clamp(min=1)
    return r, {"mod7": r}


def ab_group_alignment(model: VLM, prompts: list[VLMPrompt], cfg: GRPOConfig, env, repeats: int) -> dict:
    """Train forward/backward of one rollout batch with micro-batches rounded to whole groups (6 rows at
    micro 8, G 6) vs the raw 8 rows that straddle groups; interleaved, median of `repeats` each."""
    import time

    import grpo_core.grpo as g
    from grpo_core.losses import loss_denominator
    from grpo_core.metrics import Sums
    from grpo_core.rollout import rollout

    cfg = dataclasses.replace(cfg, beta=0.0)  # the policy pass alone; the reference pass does not change
    with torch.no_grad():
        ctx = model.prepare(prompts)
        batch = rollout(env, model, ctx, prompts, reward_fn, cfg, 0, Sums())
    denom = loss_denominator(cfg.loss_type, batch.ids.shape[0], int(batch.loss_mask.sum()), cfg.max_new_tokens)
    aligned = g.rows_per_micro
    times: dict[str, list[float]] = {"aligned": [], "straddling": []}
    for _ in range(repeats):
        for name, fn in (("aligned", aligned), ("straddling", lambda c: c.micro_batch_size)):
            g.rows_per_micro = fn
            t0 = time.perf_counter()
            g.grpo_update(model, ctx, batch, cfg, denom, Sums())
            times[name].append(time.perf_counter() - t0)
            model.zero_grad(set_to_none=True)
    g.rows_per_micro = aligned
    return {k: statistics.median(v) for k, v in times.items()} | {"runs": times}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3, help="measured steps (after 1 warm-up)")
    ap.add_argument("--mu", type=int, default=1)
    ap.add_argument("--bf16", action="store_true")
    ap.add_argument("--micro-batch", type=int, default=8)
    ap.add_argument("--new-tokens", type=int, default=128)
    ap.add_argument("--group", type=int, default=6)
    ap.add_argument("--prompt-lens", default="200,220,240,260")
    ap.add_argument("--device", default="auto")
    ap.add_argument("--threads", type=int, default=1,
                    help="intra-op threads (1: on the shared 2-core box 2 threads stall, see BENCHMARKS.md)")
    ap.add_argument("--ab-align", type=int, default=0, metavar="REPEATS",
                    help="instead: A/B of group-aligned vs group-straddling micro-batches in the train pass")
    args = ap.parse_args(argv)
    if args.threads > 0:
        torch.set_num_threads(args.threads)

    env = init_distributed(args.device)
    cfg_m = preset("small")
    cfg_m.img_context_token_id, cfg_m.pad_token_id = IMG_ID, 0
    torch.manual_seed(0)
    model = VLM(cfg_m).init_weights(std=0.02).to(env.device)
    lens = [int(x) for x in args.prompt_lens.split(",")]
    prompts = make_prompts(model, lens, images=3)
    cfg = GRPOConfig(
        steps=args.steps + 1, prompts_per_step=len(lens) * env.world_size, group_size=args.group, mu=args.mu,
        max_new_tokens=args.new_tokens, beta=0.04, lr=1e-6, micro_batch_size=args.micro_batch, bf16=args.bf16,
        progress=False, device=args.device,
    )
    if args.ab_align:
        print(json.dumps(ab_group_alignment(model, prompts, cfg, env, args.ab_align)))
        return 0
    hist = grpo_train(model, prompts, reward_fn, cfg, env=env)
    measured = hist[1:]
    result = {k.split("/")[1]: statistics.median(m[k] for m in measured) for k in PHASES}
    result.update({
        "runs_step_s": [round(m["perf/step_s"], 3) for m in measured],
        "tokens_per_s": statistics.median(m["perf/tokens_per_s"] for m in measured),
        "completion_tokens": hist[-1]["completion/length_mean"] * len(lens) * args.group,
        "device": str(env.device) if env.device.type == "cpu" else torch.cuda.get_device_name(env.device)
        if env.device.type == "cuda" else str(env.device),
        "threads": torch.get_num_threads(), "mu": args.mu, "bf16": args.bf16, "micro_batch": args.micro_batch,
        "python": platform.python_version(), "torch": torch.__version__,
    })
    if env.is_main:
        total = result["step_s"]
        for k in PHASES[:-1]:
            name = k.split("/")[1]
            print(f"{name:<20} {result[name]:8.3f} s  {100 * result[name] / total:5.1f} %")
        print(f"{'step':<20} {total:8.3f} s  (runs {result['runs_step_s']})")
        print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
