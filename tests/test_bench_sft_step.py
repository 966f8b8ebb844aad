"""bench.sft_step times what it says: its batches open with exactly the case's shared tokens, and one SFT step of
each setting trains the same (the bench itself is run by `make bench`, not here)."""

from __future__ import annotations

import copy

import torch

from bench.sft_step import CASES, IMG_ID, PAD_ID, make_batch
from grpo_core.config import SFTConfig
from grpo_core.sft import sft_train
from vlm import VLM, preset


def _micro() -> VLM:
    cfg = preset("micro")
    cfg.img_context_token_id, cfg.pad_token_id = IMG_ID, PAD_ID
    torch.manual_seed(0)
    return VLM(cfg).init_weights(std=0.1).train()


def test_batches_share_the_cases_opening_tokens():
    model = _micro()
    g = torch.Generator().manual_seed(1)
    for case, (shared, prompt_len, comp_len, batch) in CASES.items():
        prompts, comps = make_batch(model, case, g)
        assert len(prompts) == len(comps) == batch
        assert model.shared_prefix_len([torch.tensor(p.input_ids) for p in prompts]) == shared, case
        assert abs(sum(len(p.input_ids) for p in prompts) / batch - prompt_len) <= 6
        assert abs(sum(len(c) for c in comps) / batch - comp_len) <= 6


def test_one_step_of_each_setting_moves_the_weights_alike():
    model = _micro()
    prompts, comps = make_batch(model, "probe", torch.Generator().manual_seed(2))
    cfg = SFTConfig(steps=1, batch_size=len(prompts), micro_batch_size=len(prompts), lr=1e-2, warmup_steps=0,
                    progress=False)
    after = []
    for k in (8, 0):
        m = copy.deepcopy(model)
        m.shared_prefix_min = k
        (row,) = sft_train(m, list(zip(prompts, comps)), cfg, pad_id=PAD_ID)
        assert row["perf/step_s"] > 0
        after.append(m.language_model.model.layers[0].mlp.up_proj.weight.detach())
    before = model.language_model.model.layers[0].mlp.up_proj.weight.detach()
    assert (after[0] - before).abs().max() > 1e-4  # the step trained
    torch.testing.assert_close(after[0], after[1], atol=1e-5, rtol=1e-4)
