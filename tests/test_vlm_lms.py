"""The LMs of InternVL2-4B (Phi-3) and InternVL2-2B (InternLM2) against independent references on tiny random
weights: Phi-3 against transformers' Phi3ForCausalLM (LongRoPE's short and long factors, its attention factor,
padded logits and greedy generation); InternLM2, which transformers has only as remote code, against its
LlamaForCausalLM with the q / k / v weights packed into `wqkv` by hand. Then both in a released InternVL2
directory layout (InternVLChatModel config.json, their own key names)."""

from __future__ import annotations

import json
import math

import pytest
import torch
from safetensors.torch import save_file
from vlm_testlib import internlm2_llm_config, internvl_dir, phi3_llm_config, tiny_tokenizer

from vlm import VLMPrompt, load_model, load_pretrained
from vlm.internlm2 import InternLM2Config, InternLM2ForCausalLM
from vlm.phi3 import Phi3Config
from vlm.sampler import SamplingParams, left_pad, left_padded_positions

ORIG = 32  # original_max_position_embeddings of the tiny Phi-3: sequences past it use the long factors


@pytest.fixture(scope="module")
def phi3_dir(tmp_path_factory):
    from transformers import Phi3Config as HFPhi3Config
    from transformers import Phi3ForCausalLM as HFPhi3

    d = tmp_path_factory.mktemp("hf_phi3")
    tok = tiny_tokenizer()
    tok.use_template("phi3")  # the vocabulary then holds <|user|>, <|end|> ..., as Phi-3's does
    g = torch.Generator().manual_seed(3)
    head_dim = 16
    short = (1.0 + torch.rand(head_dim // 2, generator=g)).tolist()
    long = (1.0 + 8 * torch.rand(head_dim // 2, generator=g)).tolist()
    cfg = HFPhi3Config(
        vocab_size=tok.vocab_size, hidden_size=64, intermediate_size=96, num_hidden_layers=2, num_attention_heads=4,
        num_key_value_heads=2, max_position_embeddings=4 * ORIG, original_max_position_embeddings=ORIG,
        rope_parameters={"rope_type": "longrope", "rope_theta": 10000.0, "short_factor": short, "long_factor": long},
        initializer_range=0.08, pad_token_id=tok.pad_id, bos_token_id=None, eos_token_id=None,
    )
    torch.manual_seed(0)
    hf = HFPhi3(cfg).eval()
    hf.save_pretrained(d, safe_serialization=True)
    tok.save(d / "tokenizer.json")
    return d, hf, tok


def _prompts(tok):
    texts = ["the ego car keeps speed", "a pedestrian waits near the crossing while the car turns left", "stop"]
    return [torch.tensor(tok.encode(t)) for t in texts]


def test_phi3_config_reads_the_released_4b_form():
    """InternVL2-4B's llm_config as transformers 4.x wrote it: rope_scaling type "su", the original context at top
    level. The attention factor is sqrt(1 + ln 32 / ln 4096) = 1.19024 (REFERENCE.md section 2)."""
    raw = {"architectures": ["Phi3ForCausalLM"], "vocab_size": 32020, "hidden_size": 3072, "intermediate_size": 8192,
           "num_hidden_layers": 32, "num_attention_heads": 32, "num_key_value_heads": 32, "rope_theta": 10000.0,
           "rms_norm_eps": 1e-5, "max_position_embeddings": 131072, "original_max_position_embeddings": 4096,
           "rope_scaling": {"type": "su", "short_factor": [1.0] * 48, "long_factor": [2.0] * 48},
           "sliding_window": 262144, "tie_word_embeddings": False}
    c = Phi3Config.from_hf(raw)
    assert c.head_dim == 96 and c.original_max_position_embeddings == 4096 and c.sliding_window == 262144
    assert abs(c.rope_attention_factor - 1.19024) < 1e-5
    assert abs(c.rope_attention_factor - math.sqrt(1 + math.log(32) / math.log(4096))) < 1e-12
    with pytest.raises(ValueError, match="rope_short_factor has 3 factors; head_dim 96 needs 48"):
        Phi3Config.from_hf({**raw, "rope_scaling": {"type": "su", "short_factor": [1.0] * 3, "long_factor": [1.0] * 3}})
    with pytest.raises(ValueError, match="rope scaling 'yarn2' is not supported"):
        Phi3Config.from_hf({**raw, "rope_scaling": {"type": "yarn2"}})
    with pytest.raises(ValueError, match="missing key 'hidden_size' for a Phi-3 model"):
        Phi3Config.from_hf({k: v for k, v in raw.items() if k != "hidden_size"})


def test_phi3_padded_logits_match_hf_short_and_long(phi3_dir):
    d, hf, tok = phi3_dir
    ours, _ = load_pretrained(d)
    assert type(ours.cfg.lm) is Phi3Config and ours.cfg.lm.rope_attention_factor > 1.1
    ids, valid = left_pad(_prompts(tok), tok.pad_id)
    assert ids.shape[1] < ORIG  # the short factors
    g = torch.Generator().manual_seed(1)
    long_ids = torch.randint(3, tok.vocab_size, (2, ORIG + 9), generator=g)  # past ORIG: the long factors
    for x, m in ((ids, valid), (long_ids, torch.ones_like(long_ids, dtype=torch.bool))):
        with torch.no_grad():
            ref = hf(input_ids=x, attention_mask=m.long(), position_ids=left_padded_positions(m)).logits
            got = ours(x, m)
        assert ref[m].abs().max() > 0.1
        assert (got - ref).abs()[m].max().item() < 1e-4
    # The two regimes really differ: the long ids scored with the short factors would not match.
    ours.cfg.lm.original_max_position_embeddings = 10 * ORIG
    with torch.no_grad():
        wrong = ours(long_ids)
    ours.cfg.lm.original_max_position_embeddings = ORIG
    assert (wrong - hf(input_ids=long_ids).logits).abs().max().item() > 1e-2


def test_phi3_greedy_matches_hf_generate(phi3_dir):
    d, hf, tok = phi3_dir
    ours, _ = load_pretrained(d)
    prompts = _prompts(tok)
    ids, valid = left_pad(prompts, tok.pad_id)
    n = ORIG - ids.shape[1] - 1  # stays within the short factors, as HF's cache does
    with torch.no_grad():
        ref = hf.generate(input_ids=ids, attention_mask=valid.long(), max_new_tokens=n, do_sample=False,
                          pad_token_id=tok.pad_id, eos_token_id=None)[:, ids.shape[1]:]
        out = ours.generate(ours.prepare([VLMPrompt(p.tolist()) for p in prompts]), 1,
                            SamplingParams(max_new_tokens=n, greedy=True))
    assert ref.shape == (3, n) and len(set(map(tuple, ref.tolist()))) == 3
    assert torch.equal(out.ids, ref)


def _llama_reference(bias: bool, seed: int):
    from transformers import LlamaConfig, LlamaForCausalLM

    cfg = LlamaConfig(vocab_size=96, hidden_size=64, intermediate_size=80, num_hidden_layers=2, num_attention_heads=8,
                      num_key_value_heads=2, rope_theta=1e6, rms_norm_eps=1e-5, max_position_embeddings=256,
                      attention_bias=bias, tie_word_embeddings=False, initializer_range=0.08, pad_token_id=0,
                      bos_token_id=None, eos_token_id=None)
    torch.manual_seed(seed)
    llama = LlamaForCausalLM(cfg).eval()
    if bias:
        with torch.no_grad():
            for layer in llama.model.layers:
                for p in (layer.self_attn.q_proj, layer.self_attn.k_proj, layer.self_attn.v_proj,
                          layer.self_attn.o_proj):
                    p.bias.normal_(0.0, 0.08)
    return llama


def _internlm2_state(llama) -> dict[str, torch.Tensor]:
    """Llama's weights under InternLM2's names, `wqkv` packed kv head by kv head: that head's query heads, then its
    key, then its value (a loop over heads, not the einops pattern the model uses)."""
    c = llama.config
    d, groups = c.hidden_size // c.num_attention_heads, c.num_attention_heads // c.num_key_value_heads
    out = {"model.tok_embeddings.weight": llama.model.embed_tokens.weight, "model.norm.weight": llama.model.norm.weight,
           "output.weight": llama.lm_head.weight}
    for i, layer in enumerate(llama.model.layers):
        a, p = layer.self_attn, f"model.layers.{i}."
        for kind in ("weight", "bias") if c.attention_bias else ("weight",):
            q, k, v = (getattr(m, kind) for m in (a.q_proj, a.k_proj, a.v_proj))
            rows = []
            for h in range(c.num_key_value_heads):
                rows += [q[(h * groups + j) * d:(h * groups + j + 1) * d] for j in range(groups)]
                rows += [k[h * d:(h + 1) * d], v[h * d:(h + 1) * d]]
            out[p + f"attention.wqkv.{kind}"] = torch.cat(rows)
            out[p + f"attention.wo.{kind}"] = getattr(a.o_proj, kind)
        out[p + "feed_forward.w1.weight"] = layer.mlp.gate_proj.weight
        out[p + "feed_forward.w3.weight"] = layer.mlp.up_proj.weight
        out[p + "feed_forward.w2.weight"] = layer.mlp.down_proj.weight
        out[p + "attention_norm.weight"] = layer.input_layernorm.weight
        out[p + "ffn_norm.weight"] = layer.post_attention_layernorm.weight
    return {k: v.detach().clone() for k, v in out.items()}


def _internlm2_hf_config(llama) -> dict:
    """The llm_config of the Llama reference's sizes (`internlm2_llm_config` is built to match them)."""
    return internlm2_llm_config(llama.config.vocab_size, llama.config.attention_bias)


@pytest.mark.parametrize("bias", [False, True])
def test_internlm2_matches_llama_with_wqkv_split(bias):
    llama = _llama_reference(bias, seed=5 + bias)
    ours = InternLM2ForCausalLM(InternLM2Config.from_hf(_internlm2_hf_config(llama)))
    ours.load_state_dict(_internlm2_state(llama), strict=True)
    g = torch.Generator().manual_seed(2)
    ids = torch.randint(1, 96, (3, 20), generator=g)
    valid = torch.ones_like(ids, dtype=torch.bool)
    valid[1, :7] = False  # left padding
    valid[2, :15] = False
    pos = left_padded_positions(valid)
    with torch.no_grad():
        ref = llama(input_ids=ids, attention_mask=valid.long(), position_ids=pos).logits
        got = ours.lm_head(ours.model(ours.model.embed_tokens(ids), pos, valid)[0])
    assert ref[valid].abs().max() > 0.1
    assert (got - ref).abs()[valid].max().item() < 1e-4
    # A wqkv packed in plain [q; k; v] order, the easy mistake, does not match.
    state = _internlm2_state(llama)
    a = llama.model.layers[0].self_attn
    state["model.layers.0.attention.wqkv.weight"] = torch.cat((a.q_proj.weight, a.k_proj.weight, a.v_proj.weight))
    ours.load_state_dict(state, strict=True)
    with torch.no_grad():
        wrong = ours.lm_head(ours.model(ours.model.embed_tokens(ids), pos, valid)[0])
    assert (wrong - ref).abs()[valid].max().item() > 1e-2


def test_internlm2_dynamic_rope_past_its_context_is_refused():
    llama = _llama_reference(False, seed=5)
    ours = InternLM2ForCausalLM(InternLM2Config.from_hf({**_internlm2_hf_config(llama), "max_position_embeddings": 8}))
    ids = torch.ones(1, 9, dtype=torch.long)
    with pytest.raises(ValueError, match="dynamic NTK RoPE, which is not supported"):
        ours.model(ours.model.embed_tokens(ids), torch.arange(9)[None], torch.ones(1, 9, dtype=torch.bool))


@pytest.mark.parametrize("which", ["2B", "4B"])
def test_internvl2_2b_and_4b_layouts_load_with_their_keys(tmp_path, which):
    if which == "2B":
        llm, lm_cls = internlm2_llm_config(96), InternLM2Config
        keys = ("language_model.model.tok_embeddings.weight", "language_model.output.weight",
                "language_model.model.layers.1.attention.wqkv.weight",
                "language_model.model.layers.1.feed_forward.w3.weight")
    else:
        llm, lm_cls = phi3_llm_config(96), Phi3Config
        keys = ("language_model.model.embed_tokens.weight", "language_model.lm_head.weight",
                "language_model.model.layers.1.self_attn.qkv_proj.weight",
                "language_model.model.layers.1.mlp.gate_up_proj.weight")
    src = internvl_dir(tmp_path, llm, "internlm2-chat" if which == "2B" else "phi3-chat")
    assert set(keys) <= set(src.state_dict())
    loaded = load_model(tmp_path)
    assert type(loaded.cfg.lm) is lm_cls
    assert loaded.cfg.chat_template == ("chatml" if which == "2B" else "phi3")
    for k, v in src.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    # An image prompt runs end to end: the features land in the LM, and the round trip through our own layout
    # (save_pretrained writes lm_architecture) gives the same logits.
    n_img = loaded.cfg.image_tokens_per_image
    loaded.cfg.img_context_token_id = src.cfg.img_context_token_id = 9
    ids = torch.tensor([[5, 6] + [9] * n_img + [11, 12]])
    pix = torch.randn(1, 3, loaded.cfg.vision.image_size, loaded.cfg.vision.image_size,
                      generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        a = loaded(ids, pixel_values=pix)
        blank = loaded(ids, pixel_values=torch.zeros_like(pix))
    assert (a - blank).abs().max() > 1e-3  # the image matters
    from vlm import save_pretrained

    save_pretrained(loaded, tiny_tokenizer(), tmp_path / "ours")
    assert json.loads((tmp_path / "ours" / "config.json").read_text())["lm_architecture"] == lm_cls.architecture
    again = load_model(tmp_path / "ours")
    again.cfg.img_context_token_id = 9
    with torch.no_grad():
        assert torch.equal(again(ids, pixel_values=pix), a)


def test_unsupported_internvl_lm_is_named(tmp_path):
    (tmp_path / "config.json").write_text(json.dumps({
        "architectures": ["InternVLChatModel"], "llm_config": {"architectures": ["LlamaForCausalLM"]}}))
    with pytest.raises(ValueError, match="InternVL with LM 'LlamaForCausalLM' is not supported"):
        load_model(tmp_path)


def test_unknown_internvl_template_is_named(tmp_path):
    llama = _llama_reference(False, seed=5)
    llm = _internlm2_hf_config(llama)
    internvl_dir(tmp_path, llm, "vicuna_v1.1")
    with pytest.raises(ValueError, match="template 'vicuna_v1.1' is not supported"):
        load_model(tmp_path)


def test_phi3_chat_template_layout():
    """phi3-chat as InternVL2-4B writes it: <|user|>\n{Q}<|end|><|assistant|>\n, no newline after <|end|>."""
    from vlm import encode_chat, encode_prompt
    from vlm.chat import render
    from vlm.tokenizer import CHAT_TEMPLATES

    tok = tiny_tokenizer()
    tok.use_template("phi3")
    msgs = [{"role": "system", "content": "drive"}, {"role": "user", "content": "<image>\nthe car"},
            {"role": "assistant", "content": "stop"}]
    text = render(msgs, image_tokens=2, template=CHAT_TEMPLATES["phi3"])
    assert text == ("<|system|>\ndrive<|end|><|user|>\n<img><IMG_CONTEXT><IMG_CONTEXT></img>\nthe car<|end|>"
                    "<|assistant|>\nstop<|end|>")
    ids, mask = encode_chat(tok, msgs, image_tokens=2)
    assert ids == tok.encode(text)
    assert tok.decode([i for i, m in zip(ids, mask) if m]) == "stop<|end|>"
    assert ids[-1] == tok.end_of_turn_id == tok.token_id("<|end|>")
    prompt = encode_prompt(tok, msgs[:2], image_tokens=2)
    assert tok.decode(prompt).endswith("the car<|end|><|assistant|>\n")
    with pytest.raises(ValueError, match="unknown chat template 'llama3'"):
        tok.use_template("llama3")


def test_missing_special_tokens_get_mean_rows(phi3_dir, tmp_path, capsys):
    """A checkpoint whose vocabulary lacks the project's special tokens (a released Phi-3 has no <think>): they
    get new embedding and head rows at the mean of the old ones, and the old ids score as before."""
    import shutil

    d, hf, tok = phi3_dir
    for f in ("config.json", "model.safetensors"):
        shutil.copy(d / f, tmp_path / f)
    small = tiny_tokenizer()  # the same vocabulary without <|system|>, <|user|>, <|assistant|>, <|end|>
    small.tok.save(str(tmp_path / "tokenizer.json"))
    rows = hf.config.vocab_size
    cut = json.loads((tmp_path / "config.json").read_text())
    cut["vocab_size"] = rows - 4
    (tmp_path / "config.json").write_text(json.dumps(cut))
    from safetensors.torch import load_file

    state = load_file(str(tmp_path / "model.safetensors"))
    for k in ("model.embed_tokens.weight", "lm_head.weight"):
        state[k] = state[k][: rows - 4].contiguous()
    save_file(state, str(tmp_path / "model.safetensors"))
    ours, t2 = load_pretrained(tmp_path)
    assert "added 4 embedding rows, at the mean embedding, for <|system|>, <|user|>, <|assistant|>, <|end|>" in (
        capsys.readouterr().err)
    lm = ours.language_model
    assert lm.cfg.vocab_size == t2.vocab_size == rows and lm.lm_head.weight.shape[0] == rows
    assert torch.allclose(lm.model.embed_tokens.weight[-1], state["model.embed_tokens.weight"].mean(0))
    assert torch.allclose(lm.lm_head.weight[-2], state["lm_head.weight"].mean(0))
    assert ours.cfg.stop_token_ids[0] == t2.token_id("<|end|>")
    ids = torch.tensor([tok.encode("the ego car keeps speed")])
    with torch.no_grad():
        assert (ours(ids)[..., : rows - 4] - hf(input_ids=ids).logits[..., : rows - 4]).abs().max() < 1e-4
    # A tokenizer whose own vocabulary is larger than the embeddings is a mismatch, not something to grow.
    cut["vocab_size"] = rows - 20
    (tmp_path / "config.json").write_text(json.dumps(cut))
    for k in ("model.embed_tokens.weight", "lm_head.weight"):
        state[k] = state[k][: rows - 20].contiguous()
    save_file(state, str(tmp_path / "model.safetensors"))
    with pytest.raises(ValueError, match=f"{rows - 4} tokens but the model has {rows - 20} embeddings"):
        load_pretrained(tmp_path)


# The released configs' sizes (InternVL2-1B / 2B / 4B on the hub), built on the meta device.
VIT_300M = {"architectures": ["InternVisionModel"], "image_size": 448, "patch_size": 14, "hidden_size": 1024,
            "num_hidden_layers": 24, "num_attention_heads": 16, "intermediate_size": 4096, "qk_normalization": False,
            "norm_type": "layer_norm", "layer_norm_eps": 1e-6}
RELEASED_LMS = {
    "1B": ({"architectures": ["Qwen2ForCausalLM"], "vocab_size": 151655, "hidden_size": 896,
            "intermediate_size": 4864, "num_hidden_layers": 24, "num_attention_heads": 14, "num_key_value_heads": 2,
            "rope_theta": 1e6, "rms_norm_eps": 1e-6, "max_position_embeddings": 32768, "tie_word_embeddings": False},
           0.94e9),
    "2B": ({**internlm2_llm_config(92553), "hidden_size": 2048, "intermediate_size": 8192, "num_hidden_layers": 24,
            "num_attention_heads": 16, "num_key_value_heads": 8, "max_position_embeddings": 32768}, 2.2e9),
    "4B": ({**phi3_llm_config(32020), "hidden_size": 3072, "intermediate_size": 8192, "num_hidden_layers": 32,
            "num_attention_heads": 32, "num_key_value_heads": 32, "max_position_embeddings": 131072,
            "original_max_position_embeddings": 4096,
            "rope_scaling": {"type": "su", "short_factor": [1.0] * 48, "long_factor": [1.0] * 48}}, 4.15e9),
}


@pytest.mark.parametrize("which", sorted(RELEASED_LMS))
def test_released_sizes_give_the_published_parameter_counts(which):
    """InternVL2's published sizes (REFERENCE.md section 2: about 0.94B, 2.2B and 4.15B) from their configs: a
    wrong fused width (InternLM2's kv heads, Phi-3's gate_up) would be off by 4 % or more."""
    from vlm import VLM, InternViTConfig, VLMConfig
    from vlm.model import LM_CLASSES

    llm, published = RELEASED_LMS[which]
    lm = LM_CLASSES[llm["architectures"][0]][0].from_hf(llm)
    cfg = VLMConfig(lm=lm, vision=InternViTConfig.from_internvl(VIT_300M))
    with torch.device("meta"):
        n = sum(p.numel() for p in VLM(cfg).parameters())
    assert abs(n / published - 1) < 0.015, (which, n)
    assert cfg.image_tokens_per_image == 256


def test_sharded_checkpoint_with_an_index_loads(tmp_path):
    """The hub's layout for large checkpoints (InternVL2-4B's): model-0000k-of-0000n.safetensors and
    model.safetensors.index.json. A missing shard or a broken index is one clear error."""
    from safetensors.torch import load_file

    src = internvl_dir(tmp_path, phi3_llm_config(96), "phi3-chat")
    full = load_file(str(tmp_path / "model.safetensors"))
    (tmp_path / "model.safetensors").unlink()
    keys = sorted(full)
    names = ["model-00001-of-00002.safetensors", "model-00002-of-00002.safetensors"]
    halves = [keys[: len(keys) // 2], keys[len(keys) // 2 :]]
    for name, part in zip(names, halves):
        save_file({k: full[k] for k in part}, str(tmp_path / name))
    index = {"metadata": {"total_size": 0}, "weight_map": {k: n for n, part in zip(names, halves) for k in part}}
    (tmp_path / "model.safetensors.index.json").write_text(json.dumps(index))
    loaded = load_model(tmp_path)
    for k, v in src.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
    (tmp_path / names[1]).rename(tmp_path / "elsewhere.safetensors")
    with pytest.raises(FileNotFoundError, match="names model-00002-of-00002.safetensors, which is missing"):
        load_model(tmp_path)
    (tmp_path / "model.safetensors.index.json").write_text("{not json")
    with pytest.raises(ValueError, match="model.safetensors.index.json: not a safetensors index"):
        load_model(tmp_path)
