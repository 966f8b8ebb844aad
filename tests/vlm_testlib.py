"""Shared builders for the vlm tests: a tiny trained tokenizer and a random HF Qwen2 checkpoint directory."""

from __future__ import annotations

import functools
import random
from pathlib import Path

import torch

from vlm.tokenizer import Tokenizer

WORDS = (
    "the ego car keeps speed and turns left at the junction while a pedestrian waits near the crossing "
    "velocity acceleration yaw rate historical trajectory mission goal forward right left stop decelerate "
    "accelerate lane change straight meta-action camera front back image planner waypoint metres seconds"
).split()


def corpus(n: int = 400, seed: int = 0) -> list[str]:
    rng = random.Random(seed)
    lines = []
    for _ in range(n):
        words = [rng.choice(WORDS) for _ in range(rng.randint(4, 14))]
        nums = [f"({rng.uniform(-9, 30):.2f}, {rng.uniform(-5, 5):.2f})" for _ in range(rng.randint(0, 3))]
        lines.append(" ".join(words) + " " + ", ".join(nums) + ".")
    return lines


@functools.lru_cache(maxsize=1)
def tiny_tokenizer_json() -> str:
    return Tokenizer.train_bpe(corpus(), vocab_size=400).tok.to_str()


def tiny_tokenizer() -> Tokenizer:
    from tokenizers import Tokenizer as HFTokenizer

    return Tokenizer(HFTokenizer.from_str(tiny_tokenizer_json()))


def hf_qwen2_dir(path: Path, tie: bool = False, seed: int = 0, std: float = 0.08):
    """A random transformers Qwen2ForCausalLM saved with save_pretrained, plus our tokenizer.json. Returns the
    HF model (eval, fp32) and the tokenizer."""
    from transformers import Qwen2Config as HFQwen2Config
    from transformers import Qwen2ForCausalLM as HFQwen2

    tok = tiny_tokenizer()
    cfg = HFQwen2Config(
        vocab_size=tok.vocab_size, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=256, rope_theta=10000.0,
        tie_word_embeddings=tie, initializer_range=std, pad_token_id=tok.pad_id, bos_token_id=None, eos_token_id=None,
    )
    torch.manual_seed(seed)
    model = HFQwen2(cfg).eval()
    with torch.no_grad():  # biases start at 0 in HF; make them count so the bias path is tested
        for layer in model.model.layers:
            for proj in (layer.self_attn.q_proj, layer.self_attn.k_proj, layer.self_attn.v_proj):
                proj.bias.normal_(0.0, std)
    model.save_pretrained(path, safe_serialization=True)
    tok.save(Path(path) / "tokenizer.json")
    return model, tok
