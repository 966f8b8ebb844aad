"""The value-encoding init of a fresh model's number tokens (vlm.model.init_number_embeddings)."""

from __future__ import annotations

import torch

from vlm import VLM, preset
from vlm.model import init_number_embeddings, number_token_values, value_code
from vlm_testlib import tiny_tokenizer


def test_number_tokens_are_found_by_their_text():
    tok = tiny_tokenizer()
    vals = number_token_values(tok)
    assert vals, "the test corpus is full of numbers; some must be single tokens"
    for i, v in vals.items():
        text = tok.decode([i])
        assert text.strip().lstrip("-") == str(v).zfill(len(text.strip().lstrip("-")))
    # tokens that mix digits with punctuation are not numbers
    for i in range(tok.vocab_size):
        text = tok.decode([i])
        if any(ch in text for ch in "(.,)[") and i in vals:
            raise AssertionError(f"{text!r} was taken for a number")


def test_value_code_similarity_falls_with_distance():
    code = value_code(torch.arange(100), 256)
    assert torch.allclose(code.pow(2).mean(1), torch.ones(100), atol=1e-5)  # unit RMS rows
    sim = code @ code[37] / 256
    assert sim[37] > sim[38] > sim[40] > sim[47]
    assert sim[36] > 0.85 and sim[80] < 0.5


def test_init_writes_scaled_value_rows_and_leaves_other_tokens():
    tok = tiny_tokenizer()
    cfg = preset("micro", vocab_size=tok.vocab_size)
    g = torch.Generator().manual_seed(0)
    model = VLM(cfg).init_weights(generator=g)
    before = model.language_model.model.embed_tokens.weight.detach().clone()
    n = init_number_embeddings(model, tok, generator=g)
    vals = number_token_values(tok)
    assert n == len(vals) > 0
    emb = model.language_model.model.embed_tokens.weight.detach()
    other = [i for i in range(tok.vocab_size) if i not in vals]
    assert torch.equal(emb[other], before[other])
    ids = sorted(vals)
    rms = emb[ids].pow(2).mean().sqrt().item()  # std * sqrt(mix^2 + (1 - mix)^2) for unit-RMS code and noise
    assert abs(rms - 0.02 * (0.8**2 + 0.2**2) ** 0.5) < 0.0015
    head = model.language_model.lm_head.weight.detach()
    assert not cfg.lm.tie_word_embeddings and torch.allclose(
        torch.nn.functional.cosine_similarity(head[ids], emb[ids]).mean(), torch.tensor(0.94), atol=0.05)
    # equal values: close; the value code dominates the noise (mix 0.8)
    by_val: dict[int, list[int]] = {}
    for i, v in vals.items():
        by_val.setdefault(v, []).append(i)
    twins = next(ids_ for ids_ in by_val.values() if len(ids_) > 1)
    cos = torch.nn.functional.cosine_similarity(emb[twins[0]], emb[twins[1]], dim=0)
    assert 0.8 < cos < 0.999
