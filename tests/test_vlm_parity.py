"""Our Qwen2 against transformers' on a random tiny checkpoint: loading, padded logits, greedy generation, and
KV-cache decoding against a full recompute."""

from __future__ import annotations

import json

import pytest
import torch
from vlm_testlib import hf_qwen2_dir

from vlm import VLMPrompt, load_model, load_pretrained
from vlm.qwen2 import StaticKV
from vlm.sampler import SamplingParams, left_pad, left_padded_positions


@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("hf_qwen2")
    hf, tok = hf_qwen2_dir(d)
    return d, hf, tok


def _prompts(tok):
    texts = ["the ego car keeps speed", "a pedestrian waits near the crossing while the car turns left at the junction",
             "stop"]
    return [torch.tensor(tok.encode(t)) for t in texts]


def test_padded_batch_logits_match_hf(hf_dir):
    d, hf, tok = hf_dir
    ours, _ = load_pretrained(d)
    ids, valid = left_pad(_prompts(tok), tok.pad_id)
    pos = left_padded_positions(valid)
    with torch.no_grad():
        ref = hf(input_ids=ids, attention_mask=valid.long(), position_ids=pos).logits
        got = ours(ids, valid)
    diff = (got - ref).abs()[valid].max().item()
    assert diff < 1e-4, diff
    assert ref[valid].abs().max() > 0.1  # a non-degenerate reference


def test_greedy_32_tokens_match_hf_generate(hf_dir):
    d, hf, tok = hf_dir
    ours, _ = load_pretrained(d)
    prompts = _prompts(tok)
    ids, valid = left_pad(prompts, tok.pad_id)
    with torch.no_grad():
        ref = hf.generate(input_ids=ids, attention_mask=valid.long(), max_new_tokens=32, do_sample=False,
                          pad_token_id=tok.pad_id, eos_token_id=None)[:, ids.shape[1]:]
        out = ours.generate(ours.prepare([VLMPrompt(p.tolist()) for p in prompts]), 1,
                            SamplingParams(max_new_tokens=32, greedy=True))
    assert ref.shape == (3, 32)
    assert torch.equal(out.ids, ref)
    assert out.mask.all() and not out.finished.any() and out.lengths.tolist() == [32] * 3
    assert len(set(map(tuple, ref.tolist()))) == 3  # rows really differ


def test_kv_cache_decode_equals_full_recompute(hf_dir):
    d, _, tok = hf_dir
    lm = load_model(d).language_model
    prompts = _prompts(tok)[:2]
    ids, valid = left_pad(prompts, tok.pad_id)
    b, length = ids.shape
    steps = 12
    cache = StaticKV.empty(lm.cfg, b, length + steps, ids.device, torch.float32)
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        h, _ = lm.model(lm.model.embed_tokens(ids), left_padded_positions(valid), valid, cache, 0)
        seq, seq_valid = ids, valid
        for t in range(steps):
            cached = lm.lm_head(h[:, -1])
            full = lm.lm_head(lm.model(lm.model.embed_tokens(seq), left_padded_positions(seq_valid), seq_valid)[0][:, -1])
            assert (cached - full).abs().max().item() < 1e-5, t
            nxt = torch.multinomial(cached.softmax(-1), 1, generator=gen)  # sampled, so positions vary
            seq = torch.cat((seq, nxt), 1)
            seq_valid = torch.cat((seq_valid, torch.ones(b, 1, dtype=torch.bool)), 1)
            h, _ = lm.model(lm.model.embed_tokens(nxt), valid.sum(-1, keepdim=True) + t, seq_valid, cache, length + t)


def test_tied_checkpoint_loads_and_matches(tmp_path):
    hf, tok = hf_qwen2_dir(tmp_path, tie=True, seed=1)
    ours = load_model(tmp_path)
    assert ours.language_model.lm_head.weight is ours.language_model.model.embed_tokens.weight
    ids = torch.tensor([tok.encode("the ego car keeps speed and turns left")])
    with torch.no_grad():
        assert (ours(ids) - hf(input_ids=ids).logits).abs().max().item() < 1e-4


def test_missing_and_unexpected_tensors_are_named(tmp_path, hf_dir):
    from safetensors.torch import load_file, save_file

    d, _, _ = hf_dir
    for f in ("config.json", "tokenizer.json"):
        (tmp_path / f).write_text((d / f).read_text())
    state = load_file(str(d / "model.safetensors"))
    state.pop("model.layers.1.mlp.up_proj.weight")
    state["model.layers.1.mlp.extra.weight"] = torch.zeros(2)
    save_file(state, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError) as e:
        load_model(tmp_path)
    msg = str(e.value)
    assert "missing tensors: language_model.model.layers.1.mlp.up_proj.weight" in msg
    assert "unexpected tensors: language_model.model.layers.1.mlp.extra.weight" in msg


def test_unknown_architecture_and_missing_dir(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({"architectures": ["LlamaForCausalLM"]}))
    with pytest.raises(ValueError, match="unknown architecture 'LlamaForCausalLM'"):
        load_model(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such checkpoint directory"):
        load_model(tmp_path / "nope")


def test_internvl_chat_layout_loads_with_its_keys(tmp_path):
    """A released-InternVL2-style directory (InternVLChatModel config, keys vision_model./mlp1./language_model.)."""
    from safetensors.torch import save_file

    from vlm import VLM, preset

    cfg = preset("micro", vocab_size=64)
    src = VLM(cfg).init_weights()
    save_file({k: v.contiguous() for k, v in src.state_dict().items()}, str(tmp_path / "model.safetensors"))
    lm, vit = cfg.lm, cfg.vision
    (tmp_path / "config.json").write_text(json.dumps({
        "architectures": ["InternVLChatModel"], "downsample_ratio": 0.5, "ps_version": "v2", "select_layer": -1,
        "template": "Hermes-2",
        "vision_config": {"architectures": ["InternVisionModel"], "image_size": vit.image_size, "patch_size": 14,
                          "hidden_size": vit.hidden_size, "num_hidden_layers": vit.num_hidden_layers,
                          "num_attention_heads": vit.num_attention_heads, "intermediate_size": vit.intermediate_size,
                          "qk_normalization": False, "norm_type": "layer_norm", "layer_norm_eps": 1e-6,
                          "use_flash_attn": False, "drop_path_rate": 0.0},
        "llm_config": {"architectures": ["Qwen2ForCausalLM"], "vocab_size": 64, "hidden_size": lm.hidden_size,
                       "intermediate_size": lm.intermediate_size, "num_hidden_layers": lm.num_hidden_layers,
                       "num_attention_heads": lm.num_attention_heads, "num_key_value_heads": lm.num_key_value_heads,
                       "rope_theta": 5e5, "rms_norm_eps": 1e-6, "max_position_embeddings": 1024,
                       "tie_word_embeddings": False},
    }))
    loaded = load_model(tmp_path)
    assert loaded.cfg.vision.hidden_size == vit.hidden_size and loaded.cfg.lm.rope_theta == 5e5
    for k, v in src.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
