"""Soft SFT targets: the chunked log-prob against a straightforward log_softmax, and the number table."""

from __future__ import annotations

import torch

from grpo_core.logprobs import completion_logprobs
from vlm.model import number_soft_targets, number_token_values
from vlm_testlib import tiny_tokenizer


def test_soft_completion_logprobs_match_dense_cross_entropy_and_grads():
    g = torch.Generator().manual_seed(0)
    b, t, h, v, k = 3, 7, 16, 20, 3
    hidden = torch.randn(b, t, h, generator=g, dtype=torch.float64, requires_grad=True)
    weight = torch.randn(v, h, generator=g, dtype=torch.float64, requires_grad=True)
    ids = torch.randint(0, v, (b, t), generator=g)
    ids[:, 2] = 5  # token 5 plays the decimal point: the token after it gets the soft row
    mask = torch.ones(b, t, dtype=torch.bool)
    mask[2, 5:] = False
    table_ids = torch.randint(0, v, (v, k), generator=g)
    table_w = torch.rand(v, k, generator=g, dtype=torch.float64)
    table_w /= table_w.sum(1, keepdim=True)
    lp, _ = completion_logprobs(hidden, weight, ids, mask, 1.0, chunk=4, soft=(table_ids, table_w, torch.tensor([5])))
    logsm = torch.log_softmax(hidden @ weight.t(), -1)  # [B, T, V]
    ref = torch.zeros(b, t, dtype=torch.float64)
    for i in range(b):
        for j in range(t):
            if not mask[i, j]:
                continue
            if j > 0 and ids[i, j - 1] == 5:
                ref[i, j] = (table_w[ids[i, j]] * logsm[i, j, table_ids[ids[i, j]]]).sum()
            else:
                ref[i, j] = logsm[i, j, ids[i, j]]
    assert torch.allclose(lp, ref, atol=1e-10)
    assert (ids[:, 3] != ids[:, 3]).sum() == 0 and not torch.allclose(lp[:, 3], logsm[:, 3].gather(1, ids[:, 3:4])[:, 0])
    gh, gw = torch.autograd.grad(lp.sum(), (hidden, weight))
    rh, rw = torch.autograd.grad(ref.sum(), (hidden, weight))
    assert torch.allclose(gh, rh, atol=1e-10) and torch.allclose(gw, rw, atol=1e-10)


def test_number_table_spreads_over_neighbouring_values_of_the_same_kind():
    tok = tiny_tokenizer()
    ids, w = number_soft_targets(tok, sigma=1.0, radius=2)
    assert torch.allclose(w.sum(1), torch.ones(tok.vocab_size))
    vals = number_token_values(tok)
    rows = 0
    for i, v in vals.items():
        got = {int(j): float(x) for j, x in zip(ids[i], w[i]) if x > 0}
        assert max(got, key=got.get) == i  # the token itself carries the most weight
        for j in got:
            assert abs(vals[j] - v) <= 2
            assert tok.decode([j])[:1] == tok.decode([i])[:1] or not tok.decode([i])[:1].isspace()
        rows += len(got) > 1
    assert rows > 0
    word = tok.encode("velocity")[0]
    assert w[word, 0] == 1.0 and ids[word, 0] == word
