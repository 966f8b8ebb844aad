"""bench.generate races the two samplers on the same weights: for each LM family its transformers model scores a
prompt as ours does (the bench itself is run by `make bench`, not here)."""

from __future__ import annotations

import pytest
import torch

from bench.generate import hf_from_ours, phi3_pair
from vlm import VLM, preset


@pytest.mark.parametrize("lm", ["qwen2", "phi3"])
def test_the_benchs_transformers_model_holds_our_weights(lm):
    torch.manual_seed(0)
    cfg = preset("micro", text_only=True)
    if lm == "phi3":
        ours, hf = phi3_pair(cfg)
    else:
        ours = VLM(cfg).init_weights(std=0.1).eval()
        hf = hf_from_ours(ours)
    ids = torch.randint(16, cfg.lm.vocab_size, (2, 24), generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        a, b = ours(ids), hf(input_ids=ids).logits
    assert a.shape == b.shape and (a - b).abs().max().item() < 1e-4
    assert a.std().item() > 1e-3  # not a degenerate model that any mapping would match
