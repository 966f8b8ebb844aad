"""bench.prefetch measures what it says: the prompts its two settings train on carry the same tokens and load the
same pixels, and only the prefetching store reads ahead (the bench itself is run by `make bench`, not here)."""

from __future__ import annotations

import torch

from bench.prefetch import IMG_ID, PAD_ID, NoPrefetch, examples_for, write_jpegs
from drive_r1.recipes.common import ImageStore
from vlm import VLM, preset


def test_both_settings_give_the_step_the_same_examples(tmp_path):
    cfg = preset("micro")
    cfg.img_context_token_id, cfg.pad_token_id, cfg.max_tiles = IMG_ID, PAD_ID, 4
    model = VLM(cfg)
    write_jpegs(tmp_path, 2)
    ahead, inline = ImageStore.for_model(model), NoPrefetch.for_model(model)
    a, b = examples_for(model, tmp_path, 2, ahead), examples_for(model, tmp_path, 2, inline)
    assert [(p.input_ids, c) for p, c in a] == [(p.input_ids, c) for p, c in b]
    assert a[0][0].input_ids.count(IMG_ID) == 3 * cfg.image_tokens_per_image  # 16:9 in 4 tiles: 2x1 + thumbnail
    for (p, _), (q, _) in zip(a, b):
        p.prefetch(), q.prefetch()
        assert torch.equal(p.pixels(), q.pixels()) and p.pixels().shape[0] == 3
    assert ahead._loader is not None and inline._loader is None  # only the default store read ahead
