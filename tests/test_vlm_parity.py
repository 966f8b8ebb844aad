"""Our Qwen2 against transformers' on a random tiny checkpoint: loading, padded logits, greedy generation, and
KV-cache decoding against a full recompute; the grouped decoding attention against SDPA over every row's copy."""

from __future__ import annotations

import json

import pytest
import torch
import torch.nn.functional as F
from vlm_testlib import hf_qwen2_dir

from vlm import VLMPrompt, load_model, load_pretrained
from vlm.qwen2 import GroupKV, grouped_decode_attention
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
    """Two prompts of different lengths, three rows each, every row sampling its own tokens: each step's logits from
    the GroupKV cache (each prompt's K/V once) equal a full forward over that row's whole sequence."""
    d, _, tok = hf_dir
    lm = load_model(d).language_model
    ids, valid = left_pad(_prompts(tok)[:2], tok.pad_id)
    group, steps = 3, 12
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        h, kvs = lm.model(lm.model.embed_tokens(ids), left_padded_positions(valid), valid)
        cache = GroupKV.for_prompts(kvs, valid, group, steps)
        assert cache.prefix_k[0].shape[0] == 2 and cache.k[0].shape[:3] == (2 * group, kvs[0][0].shape[1], steps)
        seq, seq_valid = ids.repeat_interleave(group, 0), valid.repeat_interleave(group, 0)
        cached = lm.lm_head(h[:, -1]).repeat_interleave(group, 0)
        for t in range(steps):
            full = lm.lm_head(lm.model(lm.model.embed_tokens(seq), left_padded_positions(seq_valid), seq_valid)[0][:, -1])
            assert (cached - full).abs().max().item() < 1e-5, t
            nxt = torch.multinomial(cached.softmax(-1), 1, generator=gen)  # sampled, so a group's rows differ
            seq = torch.cat((seq, nxt), 1)
            seq_valid = torch.cat((seq_valid, torch.ones(len(seq), 1, dtype=torch.bool)), 1)
            pos = valid.sum(-1, keepdim=True).repeat_interleave(group, 0) + t
            h, _ = lm.model(lm.model.embed_tokens(nxt), pos, None, cache, t)
            cached = lm.lm_head(h[:, -1])
    assert len({tuple(r) for r in seq[:group, ids.shape[1]:].tolist()}) > 1  # one prompt's rows wrote different text


def test_group_cache_misuse_is_a_named_error(hf_dir):
    d, _, tok = hf_dir
    lm = load_model(d).language_model
    ids, valid = left_pad(_prompts(tok)[:2], tok.pad_id)
    with torch.no_grad():
        _, kvs = lm.model(lm.model.embed_tokens(ids), left_padded_positions(valid), valid)
        cache = GroupKV.for_prompts(kvs, valid, 2, 4)
        two = lm.model.embed_tokens(torch.ones(4, 2, dtype=torch.long))
        with pytest.raises(ValueError, match="one token per row at a time, got 2"):
            lm.model(two, torch.zeros(4, 2, dtype=torch.long), None, cache, 0)
        with pytest.raises(ValueError, match="key_valid is None; only a GroupKV cache"):
            lm.model(two, torch.zeros(4, 2, dtype=torch.long), None)


@pytest.mark.parametrize("n_heads,n_kv,p,group", [(4, 2, 3, 4), (3, 3, 3, 4), (8, 1, 3, 4), (4, 2, 1, 4), (4, 2, 3, 1),
                                                  (4, 2, 1, 1)],
                         ids=["gqa", "mha", "mqa", "one-prompt", "group-1", "one-row"])
@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_grouped_decode_attention_equals_sdpa_over_each_rows_copy(n_heads, n_kv, p, group, dtype):
    """Against PyTorch's SDPA on the cache as every row would hold it: its prompt's K/V copied in, left padding
    masked, then its own tokens. Both in fp32 (tight) and bf16 (to bf16's rounding, against the fp32 reference)."""
    g = torch.Generator().manual_seed(0)
    length, own, d = 9, 5, 16
    b = p * group
    q = torch.randn(b, n_heads, 1, d, generator=g)
    pk, pv = torch.randn(p, n_kv, length, d, generator=g), torch.randn(p, n_kv, length, d, generator=g)
    k, v = torch.randn(b, n_kv, own, d, generator=g), torch.randn(b, n_kv, own, d, generator=g)
    valid = torch.ones(p, length, dtype=torch.bool)
    valid[0, :4], valid[-1, :1] = False, False  # left padding
    keys = torch.cat((pk.repeat_interleave(group, 0), k), 2).repeat_interleave(n_heads // n_kv, 1)
    vals = torch.cat((pv.repeat_interleave(group, 0), v), 2).repeat_interleave(n_heads // n_kv, 1)
    mask = torch.cat((valid.repeat_interleave(group, 0), torch.ones(b, own, dtype=torch.bool)), 1)[:, None, None]
    ref = F.scaled_dot_product_attention(q, keys, vals, attn_mask=mask)  # [B, Hq, 1, D]
    bias = torch.zeros(p, length).masked_fill(~valid, float("-inf"))[:, None, None]
    got = grouped_decode_attention(q.to(dtype), pk.to(dtype), pv.to(dtype), bias, k.to(dtype), v.to(dtype), group)
    assert got.shape == ref.shape and got.dtype == dtype
    err = (got.float() - ref).abs().max().item()
    assert err < (1e-6 if dtype == torch.float32 else 3e-2), err
    # the padding is really masked: unmasking it moves the first prompt's rows
    loose = F.scaled_dot_product_attention(q, keys, vals)
    assert (loose[:group] - ref[:group]).abs().max() > 0.05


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


def _lm(kind: str):
    from vlm.internlm2 import InternLM2Config, InternLM2ForCausalLM
    from vlm.phi3 import Phi3Config, Phi3ForCausalLM
    from vlm.qwen2 import Qwen2Config, Qwen2ForCausalLM

    sizes = dict(vocab_size=64, hidden_size=32, intermediate_size=48, num_hidden_layers=3, num_attention_heads=4,
                 num_key_value_heads=2, max_position_embeddings=128)
    cls, cfg = {"qwen2": (Qwen2ForCausalLM, Qwen2Config), "phi3": (Phi3ForCausalLM, Phi3Config),
                "internlm2": (InternLM2ForCausalLM, InternLM2Config)}[kind]
    torch.manual_seed(0)
    lm = cls(cfg(**sizes))
    with torch.no_grad():
        for p in lm.parameters():
            p.normal_(0, 0.2)
    return lm.model


@pytest.mark.parametrize("kind", ["qwen2", "phi3", "internlm2"])
@pytest.mark.parametrize("prefix", [False, True])
@pytest.mark.parametrize("keep", [1, 3])
def test_keep_last_equals_the_full_forwards_tail_with_grads(kind, prefix, keep):
    """Qwen2Model.forward(keep_last=k): the final layer runs the other tokens only as far as their K/V. Its hidden
    states must be the full forward's last k, its K/V the full forward's, and so must the gradients of a loss on
    both, over left-padded rows and after a computed prefix (the shared-opening path of VLM._prompt_states)."""
    lm = _lm(kind)
    g = torch.Generator().manual_seed(1)
    b, t, s = 3, 9, 4 if prefix else 0
    embeds = torch.randn(b, t, 32, generator=g)
    own = torch.ones(b, t, dtype=torch.bool)
    own[0, :3] = False  # left padding
    own[2, :1] = False
    pos = s + left_padded_positions(own)
    valid = torch.cat((torch.ones(b, s, dtype=torch.bool), own), dim=1)
    w_h, w_kv = torch.randn(keep, 32, generator=g), torch.randn(8, generator=g)  # head_dim 8

    def run(keep_last):
        lm.zero_grad()
        kv = None
        if prefix:
            _, kv = lm(torch.randn(1, s, 32, generator=torch.Generator().manual_seed(2)),
                       torch.arange(s)[None], torch.ones(1, s, dtype=torch.bool))
            kv = [(k.expand(b, -1, -1, -1), v.expand(b, -1, -1, -1)) for k, v in kv]
        h, kvs = lm(embeds, pos, valid, kv, s, keep_last=keep_last)
        h = h[:, -keep:]
        loss = (h * w_h).sum() + sum((k[:, :, -2:] @ w_kv).sum() + (v @ w_kv).pow(2).sum() for k, v in kvs)
        loss.backward()
        return h.detach(), [(k.detach(), v.detach()) for k, v in kvs], {n: p.grad.clone() for n, p in
                                                                          lm.named_parameters() if p.grad is not None}

    h_full, kv_full, g_full = run(0)
    h_keep, kv_keep, g_keep = run(keep)
    assert h_keep.shape == (b, keep, 32)
    torch.testing.assert_close(h_keep, h_full, rtol=0, atol=2e-6)
    for (k1, v1), (k2, v2) in zip(kv_full, kv_keep):
        torch.testing.assert_close(k2, k1, rtol=0, atol=2e-6)
        torch.testing.assert_close(v2, v1, rtol=0, atol=2e-6)
    assert g_keep.keys() == g_full.keys()
    for n in g_full:
        torch.testing.assert_close(g_keep[n], g_full[n], rtol=1e-5, atol=1e-5, msg=lambda m, n=n: f"{n}: {m}")
    # and the saving is real: the final layer's MLP ran on the kept tokens only, the one before it on all
    seen = []
    mlps = [getattr(layer, "mlp", None) or layer.feed_forward for layer in lm.layers]
    hooks = [m.register_forward_hook(lambda m, args, out: seen.append(args[0].shape[1])) for m in mlps[-2:]]
    run(keep)
    for hk in hooks:
        hk.remove()
    assert seen[-2:] == [t, keep]  # (with a prefix, its own pass ran first)


def test_keep_last_out_of_range_is_a_named_error():
    lm = _lm("qwen2")
    x, valid = torch.randn(1, 4, 32), torch.ones(1, 4, dtype=torch.bool)
    with pytest.raises(ValueError, match="keep_last 5 is outside 0 .. 4"):
        lm(x, torch.arange(4)[None], valid, keep_last=5)
