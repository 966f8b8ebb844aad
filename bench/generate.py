"""Sampler throughput: our prefix-shared KV-cache sampler vs transformers' `generate`, on the SAME `small` weights.

`--lm qwen2` (default) runs the `small` preset's Qwen2 (InternVL2-1B's LM family) against `Qwen2ForCausalLM`;
`--lm phi3` runs a Phi-3 of the same sizes (InternVL2-4B's LM family: fused qkv_proj / gate_up_proj, LongRoPE)
against `Phi3ForCausalLM`.

Batch 24 = 4 prompts x G 6, 128 new tokens each (no stop tokens, so every row runs to the end), fp32 for both,
plus our bf16 number where the CPU has native bf16 (`grpo_core.train_common.bf16_native`). Runs are interleaved
in one process and the median of `--repeats` is reported.
The last line is JSON: {"ours_tok_s", "hf_tok_s", "ratio", ...}.

    python -m bench.generate [--lm qwen2|phi3] [--repeats 3] [--new-tokens 128]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time

import torch

from grpo_core.train_common import bf16_native
from vlm import VLM, VLMPrompt, preset
from vlm.sampler import SamplingParams, left_pad


def hf_from_ours(model: VLM):
    """A transformers Qwen2ForCausalLM holding our LM's weights (keys equal up to the `language_model.` prefix)."""
    from transformers import Qwen2Config, Qwen2ForCausalLM

    c = model.cfg.lm
    hcfg = Qwen2Config(
        vocab_size=c.vocab_size, hidden_size=c.hidden_size, intermediate_size=c.intermediate_size,
        num_hidden_layers=c.num_hidden_layers, num_attention_heads=c.num_attention_heads,
        num_key_value_heads=c.num_key_value_heads, max_position_embeddings=c.max_position_embeddings,
        rope_theta=c.rope_theta, rms_norm_eps=c.rms_norm_eps, tie_word_embeddings=c.tie_word_embeddings,
        pad_token_id=0, bos_token_id=None, eos_token_id=None,
    )
    hf = Qwen2ForCausalLM(hcfg).eval()
    hf.load_state_dict(model.language_model.state_dict(), strict=True)
    return hf


def phi3_pair(cfg):
    """Our VLM with a Phi-3 LM of `cfg.lm`'s sizes (LongRoPE factors drawn once, short and long), and a transformers
    Phi3ForCausalLM holding the same weights (module names equal to its keys)."""
    from dataclasses import replace

    from transformers import Phi3Config, Phi3ForCausalLM

    from vlm.model import LM_CLASSES

    c = cfg.lm
    g = torch.Generator().manual_seed(0)
    half = c.head_dim // 2
    hcfg = Phi3Config(
        vocab_size=c.vocab_size, hidden_size=c.hidden_size, intermediate_size=c.intermediate_size,
        num_hidden_layers=c.num_hidden_layers, num_attention_heads=c.num_attention_heads,
        num_key_value_heads=c.num_key_value_heads, max_position_embeddings=4 * c.max_position_embeddings,
        original_max_position_embeddings=c.max_position_embeddings, rms_norm_eps=1e-5, tie_word_embeddings=False,
        rope_parameters={"rope_type": "longrope", "rope_theta": 1e4,
                         "short_factor": (1 + torch.rand(half, generator=g)).tolist(),
                         "long_factor": (1 + 8 * torch.rand(half, generator=g)).tolist()},
        pad_token_id=0, bos_token_id=None, eos_token_id=None,
    )
    ours = VLM(replace(cfg, lm=LM_CLASSES["Phi3ForCausalLM"][0].from_hf(hcfg.to_dict()))).init_weights().eval()
    hf = Phi3ForCausalLM(hcfg).eval()
    hf.load_state_dict(ours.language_model.state_dict(), strict=True)
    return ours, hf


# A drive-r1 planning prompt (system + ego state + history + 3 cameras x 16 image tokens at 112 px) is about
# 200-260 tokens with a 2048-token BPE; `--prompt-lens` changes it.
DEFAULT_PROMPT_LENS = "200,220,240,260"


def prompts(vocab: int, lengths, seed: int = 0) -> list[list[int]]:
    g = torch.Generator().manual_seed(seed)
    return [torch.randint(16, vocab, (n,), generator=g).tolist() for n in lengths]


def run_ours(model: VLM, ps, group: int, new: int, seed: int) -> tuple[float, int]:
    params = SamplingParams(max_new_tokens=new, temperature=0.9, stop_token_ids=())
    t0 = time.perf_counter()
    ctx = model.prepare([VLMPrompt(p) for p in ps])
    out = model.generate(ctx, group, params, torch.Generator().manual_seed(seed))
    dt = time.perf_counter() - t0
    return dt, int(out.lengths.sum())


def run_hf(hf, ps, group: int, new: int, seed: int) -> tuple[float, int]:
    ids, valid = left_pad([torch.tensor(p) for p in ps], 0)
    torch.manual_seed(seed)
    t0 = time.perf_counter()
    with torch.no_grad():
        out = hf.generate(input_ids=ids, attention_mask=valid.long(), do_sample=True, temperature=0.9, top_p=1.0,
                          top_k=0, num_return_sequences=group, max_new_tokens=new, min_new_tokens=new,
                          pad_token_id=0, eos_token_id=None)
    dt = time.perf_counter() - t0
    return dt, int(out[:, ids.shape[1]:].numel())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--lm", choices=("qwen2", "phi3"), default="qwen2", help="the LM family (default qwen2)")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--new-tokens", type=int, default=128)
    ap.add_argument("--group", type=int, default=6)
    ap.add_argument("--prompt-lens", default=DEFAULT_PROMPT_LENS, help="comma-separated prompt lengths")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0 = torch's default)")
    args = ap.parse_args(argv)
    if args.threads > 0:
        # On a shared 2-core machine two threads per op stall whenever the other core is busy; one is steadier.
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset("small", text_only=True)
    if args.lm == "phi3":
        model, hf = phi3_pair(cfg)
        cfg = model.cfg
    else:
        model = VLM(cfg).init_weights().eval()
        hf = hf_from_ours(model)
    bf16 = None
    if bf16_native("cpu"):
        bf16 = VLM(cfg).eval()
        bf16.load_state_dict(model.state_dict())
        bf16 = bf16.to(torch.bfloat16)
    else:  # emulated bf16 runs tens of times slower than fp32: not worth a column
        print("no native bf16 on this CPU (AMX-BF16 or AVX512-BF16): the bf16 column is skipped", flush=True)
    ps = prompts(cfg.lm.vocab_size, [int(x) for x in args.prompt_lens.split(",")])
    new, g = args.new_tokens, args.group
    run_ours(model, ps, g, 8, 0)  # warm-up: allocator, kernels
    run_hf(hf, ps, g, 8, 0)
    runs = [("ours", run_ours, model), ("hf", run_hf, hf)]
    if bf16 is not None:
        run_ours(bf16, ps, g, 8, 0)
        runs.append(("ours_bf16", run_ours, bf16))
    rates: dict[str, list[float]] = {name: [] for name, _, _ in runs}
    for r in range(args.repeats):
        for name, fn, m in runs:
            dt, n = fn(m, ps, g, new, r)
            assert n == len(ps) * g * new, (name, n)
            rates[name].append(n / dt)
            print(f"run {r} {name:<10} {n} tokens in {dt:6.2f} s = {n / dt:8.1f} tok/s", flush=True)
    med = {k: statistics.median(v) for k, v in rates.items()}
    print(f"\n| sampler | tok/s (median of {args.repeats}) |\n|---|---|")
    for k, v in med.items():
        print(f"| {k} | {v:.0f} |")
    result = {
        "lm": args.lm,
        "ours_tok_s": round(med["ours"], 1),
        "hf_tok_s": round(med["hf"], 1),
        "ratio": round(med["ours"] / med["hf"], 2),
        "ours_bf16_tok_s": round(med["ours_bf16"], 1) if "ours_bf16" in med else None,
        # ours/hf within each repeat: steadier than the ratio of medians when other jobs share the cores
        "ratio_per_repeat": [round(a / b, 2) for a, b in zip(rates["ours"], rates["hf"])],
        "batch": len(ps) * g,
        "new_tokens": new,
        "prompt_lengths": [len(p) for p in ps],
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": platform.processor() or platform.machine(),
    }
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
