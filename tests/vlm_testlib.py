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


def internvl_dir(path: Path, llm_config: dict, template: str, seed: int = 0):
    """A released-layout InternVL2 directory (InternVLChatModel config.json, the LM's own key names) around the micro
    ViT and the LM `llm_config` describes (its "architectures" picks Qwen2, InternLM2 or Phi-3). Returns the VLM
    whose random weights it holds; no tokenizer.json is written."""
    import json
    from dataclasses import replace

    from safetensors.torch import save_file

    from vlm import VLM, preset
    from vlm.model import LM_CLASSES

    cfg = replace(preset("micro"), lm=LM_CLASSES[llm_config["architectures"][0]][0].from_hf(llm_config))
    src = VLM(cfg).init_weights(generator=torch.Generator().manual_seed(seed))
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(Path(path) / "model.safetensors"))
    vit = cfg.vision
    (Path(path) / "config.json").write_text(json.dumps({
        "architectures": ["InternVLChatModel"], "downsample_ratio": 0.5, "ps_version": "v2", "select_layer": -1,
        "template": template, "dynamic_image_size": True, "min_dynamic_patch": 1, "max_dynamic_patch": 12,
        "use_thumbnail": True,  # the tiling keys of the released InternVL configs read here
        "vision_config": {"architectures": ["InternVisionModel"], "image_size": vit.image_size, "patch_size": 14,
                          "hidden_size": vit.hidden_size, "num_hidden_layers": vit.num_hidden_layers,
                          "num_attention_heads": vit.num_attention_heads, "intermediate_size": vit.intermediate_size,
                          "qk_normalization": False, "norm_type": "layer_norm", "layer_norm_eps": 1e-6},
        "llm_config": llm_config,
    }))
    return src


def phi3_llm_config(vocab_size: int) -> dict:
    """A micro Phi-3 llm_config in InternVL2-4B's form (rope_scaling "su", the original context at top level)."""
    return {"architectures": ["Phi3ForCausalLM"], "vocab_size": vocab_size, "hidden_size": 64,
            "intermediate_size": 80, "num_hidden_layers": 2, "num_attention_heads": 4, "num_key_value_heads": 4,
            "rope_theta": 1e4, "max_position_embeddings": 4096, "original_max_position_embeddings": 1024,
            "rope_scaling": {"type": "su", "short_factor": [1.5] * 8, "long_factor": [3.0] * 8}}


def internlm2_llm_config(vocab_size: int, bias: bool = False) -> dict:
    """A micro InternLM2 llm_config in InternVL2-2B's form (remote-code keys: bias, rope_scaling type/factor)."""
    return {"architectures": ["InternLM2ForCausalLM"], "vocab_size": vocab_size, "hidden_size": 64,
            "intermediate_size": 80, "num_hidden_layers": 2, "num_attention_heads": 8, "num_key_value_heads": 2,
            "rope_theta": 1e6, "rms_norm_eps": 1e-5, "max_position_embeddings": 256, "bias": bias,
            "rope_scaling": {"type": "dynamic", "factor": 2.0}, "tie_word_embeddings": False}


# InternLM2's own trainer settings as its tokenizer.model records them are not known here; these cover what its
# converter handles: BPE, byte fallback, no dummy prefix, identity normalisation, user-defined chat tokens.
INTERNLM2_LIKE = dict(byte_fallback=True, split_digits=True, add_dummy_prefix=False, remove_extra_whitespaces=False,
                      allow_whitespace_only_pieces=True, normalization_rule_name="identity",
                      user_defined_symbols=["<|im_end|>", "<|im_start|>"])


def train_spm(path: Path, lines, vocab_size: int = 2000, **kw):
    """Train a sentencepiece model on `lines` (the reference library, a test dependency), write it to `path` and
    return its processor."""
    import io

    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(sentence_iterator=iter(lines), model_writer=buf, vocab_size=vocab_size,
                                   model_type=kw.pop("model_type", "bpe"), character_coverage=0.995, minloglevel=2,
                                   **kw)
    Path(path).write_bytes(buf.getvalue())
    return spm.SentencePieceProcessor(model_proto=buf.getvalue())


def internlm2_tokenizer_dir(d: Path, lines, vocab_size: int = 2000):
    """An InternVL2-2B-style tokenizer in `d`: a sentencepiece BPE tokenizer.model trained on `lines`, the chat tokens
    as user-defined pieces, and a tokenizer_config.json (InternLM2Tokenizer, <s> as BOS, InternVL's image tokens
    added after the vocabulary). Returns the reference processor and the vocabulary size with the added tokens."""
    import json

    sp = train_spm(Path(d) / "tokenizer.model", lines, vocab_size, **INTERNLM2_LIKE)
    n = sp.get_piece_size()
    added = {str(i): {"content": t, "special": True} for i, t in [(0, "<unk>"), (1, "<s>"), (2, "</s>")]}
    added.update({str(n + k): {"content": t, "special": True}
                  for k, t in enumerate(["<img>", "</img>", "<IMG_CONTEXT>"])})
    (Path(d) / "tokenizer_config.json").write_text(json.dumps({
        "tokenizer_class": "InternLM2Tokenizer", "bos_token": "<s>", "eos_token": "</s>",
        "added_tokens_decoder": added}))
    return sp, n + 3
