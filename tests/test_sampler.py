"""The prefix-shared sampler and the Policy methods of the VLM, against independent per-prompt runs and a plain
full-sequence forward."""

from __future__ import annotations

import math

import pytest
import torch
from vlm_testlib import tiny_tokenizer

from vlm import VLM, VLMPrompt, encode_prompt, preset
from vlm.sampler import SamplingParams, filter_logits, median_number_tokens, number_table, sample_categorical

STOP = 7  # an arbitrary id used as the stop token in the tests below


def _model(seed: int = 0) -> tuple[VLM, object]:
    tok = tiny_tokenizer()
    cfg = preset("micro", vocab_size=tok.vocab_size)
    cfg.img_context_token_id, cfg.pad_token_id = tok.img_context_id, tok.pad_id
    torch.manual_seed(seed)
    return VLM(cfg).init_weights(std=0.1).eval(), tok


def _prompts(model: VLM, tok) -> list[VLMPrompt]:
    """Three prompts of different lengths: two images, none, one image."""
    n = model.cfg.image_tokens_per_image
    size = model.cfg.vision.image_size
    g = torch.Generator().manual_seed(1)
    msgs = [
        "CAM_FRONT: <image>\nCAM_BACK: <image>\nthe ego car keeps speed",
        "a pedestrian waits near the crossing while the car turns left at the junction and then stops",
        "<image> stop",
    ]
    out = []
    for text in msgs:
        k = text.count("<image>")
        ids = encode_prompt(tok, [{"role": "user", "content": text}], n)
        out.append(VLMPrompt(ids, torch.randn(k, 3, size, size, generator=g) if k else None))
    return out


@pytest.fixture(scope="module")
def setup():
    model, tok = _model()
    return model, tok, _prompts(model, tok)


def test_group_shared_greedy_equals_independent_unpadded_runs(setup):
    model, _, prompts = setup
    params = SamplingParams(max_new_tokens=16, greedy=True)
    group = model.generate(model.prepare(prompts), 3, params)
    for p, prompt in enumerate(prompts):
        alone = model.generate(model.prepare([prompt]), 1, params)
        for g in range(3):
            assert torch.equal(group.ids[p * 3 + g], alone.ids[0]), (p, g)
            assert torch.allclose(group.logprobs[p * 3 + g], alone.logprobs[0], atol=1e-5)
    assert not torch.equal(group.ids[0], group.ids[3])  # different prompts, different text


def test_sampled_logprobs_equal_recomputed_from_completion_hidden(setup):
    model, _, prompts = setup
    temp = 0.8
    params = SamplingParams(max_new_tokens=12, temperature=temp, stop_token_ids=tuple(range(STOP, STOP + 60)))
    ctx = model.prepare(prompts)
    out = model.generate(ctx, 4, params, torch.Generator().manual_seed(3))
    assert out.finished.any() and out.mask.float().mean() < 1  # some rows stopped early, so masking is exercised
    rows = torch.arange(3).repeat_interleave(4)
    with torch.no_grad():
        h = model.completion_hidden(ctx, rows, out.ids, out.mask)
    logp = torch.log_softmax(h @ model.output_embedding().T / temp, -1).gather(-1, out.ids[..., None])[..., 0]
    assert (logp[out.mask] - out.logprobs[out.mask]).abs().max().item() < 1e-5
    assert (out.logprobs[~out.mask] == 0).all()


def test_completion_hidden_equals_full_sequence_forward(setup):
    model, tok, prompts = setup
    ctx = model.prepare(prompts)
    g = torch.Generator().manual_seed(5)
    rows = torch.tensor([2, 0, 2, 1])  # unsorted, repeated prompts
    comp = torch.randint(20, tok.vocab_size, (4, 6), generator=g)
    mask = torch.ones(4, 6, dtype=torch.bool)
    with torch.no_grad():
        h = model.completion_hidden(ctx, rows, comp, mask)
        for b, p in enumerate(rows.tolist()):
            ids = torch.tensor(prompts[p].input_ids + comp[b].tolist())[None]
            full = model.hidden_states(ids, pixel_values=prompts[p].pixel_values)[0]
            n = len(prompts[p].input_ids)
            assert (h[b] - full[n - 1 : n + 5]).abs().max().item() < 1e-5, b


def test_seeded_and_reproducible(setup):
    model, _, prompts = setup
    ctx = model.prepare(prompts)
    params = SamplingParams(max_new_tokens=10, temperature=1.0, top_p=0.9, top_k=50)
    a = model.generate(ctx, 2, params, torch.Generator().manual_seed(11))
    b = model.generate(ctx, 2, params, torch.Generator().manual_seed(11))
    c = model.generate(ctx, 2, params, torch.Generator().manual_seed(12))
    assert torch.equal(a.ids, b.ids) and torch.equal(a.logprobs, b.logprobs)
    assert not torch.equal(a.ids, c.ids)
    assert not torch.equal(a.ids[0], a.ids[1])  # rows of one group sample independently


def test_stop_tokens_mask_and_early_exit(setup):
    model, tok, prompts = setup
    stops = tuple(range(STOP, STOP + 150))
    out = model.generate(model.prepare(prompts), 4, SamplingParams(max_new_tokens=40, temperature=1.0,
                                                                   stop_token_ids=stops), torch.Generator().manual_seed(0))
    assert out.ids.shape[1] < 40  # the loop left as soon as every row had stopped
    assert out.finished.all()
    stop_set = set(stops)
    for row, n, mask in zip(out.ids.tolist(), out.lengths.tolist(), out.mask):
        assert row[n - 1] in stop_set and not stop_set & set(row[: n - 1])
        assert row[n:] == [tok.pad_id] * (len(row) - n)
        assert mask[:n].all() and not mask[n:].any()


def test_length_finish_and_multi_token_stop_sequence(setup):
    model, _, prompts = setup
    ctx = model.prepare(prompts[:1])
    params = SamplingParams(max_new_tokens=8, temperature=1.0)
    free = model.generate(ctx, 1, params, torch.Generator().manual_seed(4))
    assert free.lengths.tolist() == [8] and not free.finished.any()
    seq = free.ids[0, 2:4].tolist()
    cut = model.generate(ctx, 1, params, torch.Generator().manual_seed(4), stop_sequences=[seq])
    assert cut.finished.all() and cut.lengths.tolist() == [4]
    assert torch.equal(cut.ids[0], free.ids[0, :4])


def test_top_k_1_is_greedy(setup):
    model, _, prompts = setup
    ctx = model.prepare(prompts)
    greedy = model.generate(ctx, 2, SamplingParams(max_new_tokens=8, greedy=True))
    top1 = model.generate(ctx, 2, SamplingParams(max_new_tokens=8, temperature=0.7, top_k=1),
                          torch.Generator().manual_seed(0))
    assert torch.equal(greedy.ids, top1.ids)


def test_greedy_first_decodes_each_groups_first_row_greedily_and_samples_the_rest(setup):
    # GRPO's greedy_rollout: row p*G is the greedy completion of prompt p; its log-probs (like the sampled rows')
    # are those of the tempered softmax, as the engine recomputes them; the other rows are the seed's draws.
    model, _, prompts = setup
    ctx = model.prepare(prompts)
    temp = 0.8
    stops = tuple(range(STOP, STOP + 60))
    params = SamplingParams(max_new_tokens=12, temperature=temp, stop_token_ids=stops, greedy_first=True)
    out = model.generate(ctx, 4, params, torch.Generator().manual_seed(3))
    greedy = model.generate(ctx, 1, SamplingParams(max_new_tokens=12, greedy=True, stop_token_ids=stops))
    for p in range(3):
        n = int(greedy.lengths[p])
        assert int(out.lengths[4 * p]) == n and torch.equal(out.ids[4 * p, :n], greedy.ids[p, :n]), p
    assert not any(torch.equal(out.ids[4 * p + 1], out.ids[4 * p]) for p in range(3))  # the rest are draws
    rows = torch.arange(3).repeat_interleave(4)
    with torch.no_grad():
        h = model.completion_hidden(ctx, rows, out.ids, out.mask)
    logp = torch.log_softmax(h @ model.output_embedding().T / temp, -1).gather(-1, out.ids[..., None])[..., 0]
    assert (logp[out.mask] - out.logprobs[out.mask]).abs().max().item() < 1e-5
    plain = model.generate(ctx, 4, SamplingParams(max_new_tokens=12, temperature=temp, stop_token_ids=stops),
                           torch.Generator().manual_seed(3))
    assert not torch.equal(plain.ids[0::4], out.ids[0::4])  # without it the first rows are draws too


def test_filter_logits_hand_values():
    logits = torch.tensor([[math.log(0.5), math.log(0.3), math.log(0.15), math.log(0.05)]])
    keep = lambda x: torch.isfinite(x)[0].tolist()  # noqa: E731
    assert keep(filter_logits(logits, 0, 0.7)) == [True, True, False, False]
    assert keep(filter_logits(logits, 0, 0.81)) == [True, True, True, False]
    assert keep(filter_logits(logits, 0, 0.4)) == [True, False, False, False]
    assert keep(filter_logits(logits, 3, 1.0)) == [True, True, True, False]
    assert keep(filter_logits(logits[:, [2, 0, 3, 1]], 0, 0.7)) == [False, True, False, True]  # order-free


def _median_number_slow(probs: list[float], values: list[float], argmax: int, keep: float = 0.05) -> int:
    """One row, written out: the number token nearest the median of the number-token distribution."""
    nums = sorted((v, i) for i, v in enumerate(values) if not math.isnan(v))
    mass = sum(probs[i] for _, i in nums)
    if math.isnan(values[argmax]) or mass <= 0.5:
        return argmax
    acc, med = 0.0, None
    for v, i in nums:
        acc += probs[i] / mass
        if acc >= 0.5:
            med = v
            break
    best = max(probs[i] for _, i in nums)
    cands = [(abs(v - med), -probs[i], i) for v, i in nums if probs[i] >= keep * best]
    return min(cands)[2]


def test_median_number_tokens_hand_values_and_slow_reference():
    nan = float("nan")
    # tokens: 0 "a", 1 "10", 2 "11", 3 "12", 4 "13", 5 "b"
    values = torch.tensor([nan, 10.0, 11.0, 12.0, 13.0, nan])
    ids, vals = number_table(values, torch.device("cpu"))
    assert ids.tolist() == [1, 2, 3, 4] and vals.tolist() == [10, 11, 12, 13]
    rows = [
        [0.00, 0.40, 0.05, 0.25, 0.30, 0.00],  # mode 10, median 12 (cdf .40 .45 .70)
        [0.00, 0.10, 0.60, 0.20, 0.10, 0.00],  # mode = median = 11
        [0.60, 0.30, 0.00, 0.00, 0.10, 0.00],  # argmax is not a number: untouched
        [0.10, 0.35, 0.00, 0.00, 0.30, 0.25],  # number mass 0.65: 10 holds 0.54 of it, so the median is 10
        [0.00, 0.50, 0.00, 0.49, 0.00, 0.01],  # median 10 (cdf reaches .5 at 10 after renorm .505)
        [0.00, 0.45, 0.0045, 0.00, 0.5455, 0.00],  # median 13 (cdf .45 .4545 .4545 1)
    ]
    logits = torch.tensor(rows).clamp_min(1e-9).log()
    got = median_number_tokens(logits, logits.argmax(-1), ids, vals).tolist()
    assert got == [3, 2, 0, 1, 1, 4]
    g = torch.Generator().manual_seed(0)
    vals_v = [nan, 3.0, 7.0, 1.0, nan, 12.0, 5.0, 0.0, 9.0, nan]  # unsorted values, three non-numbers
    table = number_table(torch.tensor(vals_v), torch.device("cpu"))
    for _ in range(200):
        p = torch.rand(len(vals_v), generator=g) ** 3
        p = p / p.sum()
        lg = p.log()
        am = int(lg.argmax())
        want = _median_number_slow(p.tolist(), vals_v, am)
        assert int(median_number_tokens(lg[None], lg.argmax(-1, keepdim=True).view(1), *table)) == want


def test_greedy_with_number_values_changes_only_number_tokens(setup):
    model, tok, prompts = setup
    ctx = model.prepare(prompts)
    plain = model.generate(ctx, 1, SamplingParams(max_new_tokens=12, greedy=True))
    values = torch.full((model.cfg.lm.vocab_size,), float("nan"))
    values[:: 2] = torch.arange(0, model.cfg.lm.vocab_size, 2).float()  # every even id "is a number"
    med = model.generate(ctx, 1, SamplingParams(max_new_tokens=12, greedy=True, number_values=values))
    # Up to the first step where the median rule picks another token, the two runs agree token for token, and
    # that first differing token is a number token in both runs.
    differs = (plain.ids != med.ids).any(-1)
    assert bool(differs.any())  # the rule fired somewhere, so the check below is not empty
    diff = (plain.ids != med.ids).float().argmax(-1)
    for row, t in enumerate(diff.tolist()):
        if bool(differs[row]):
            assert plain.ids[row, t] % 2 == 0 and med.ids[row, t] % 2 == 0


def test_completion_hidden_grad_and_frozen_vision(setup):
    model, tok, prompts = setup
    for p in model.vision_model.parameters():
        p.requires_grad_(False)
    try:
        ctx = model.prepare(prompts)
        assert all(f is None or not f.requires_grad for f in ctx.vit_features)
        comp = torch.full((3, 4), 30)
        h = model.completion_hidden(ctx, torch.arange(3), comp, torch.ones(3, 4, dtype=torch.bool))
        h.sum().backward()
        assert model.mlp1[1].weight.grad.abs().sum() > 0  # the projector trains through the stored features
        assert model.language_model.model.layers[0].self_attn.q_proj.weight.grad.abs().sum() > 0
        assert all(p.grad is None for p in model.vision_model.parameters())
    finally:
        for p in model.vision_model.parameters():
            p.requires_grad_(True)
        model.zero_grad(set_to_none=True)


def test_trainable_vision_is_encoded_where_used(setup):
    # prepare() skips the no-grad ViT pass a training step would throw away; a no-grad use encodes every
    # prompt's images once, caches them, and gives the same hidden states as the grad path.
    model, tok, prompts = setup
    ctx = model.prepare(prompts)
    assert all(f is None for f in ctx.vit_features)
    comp = torch.full((3, 4), 30)
    mask = torch.ones(3, 4, dtype=torch.bool)
    with torch.no_grad():
        h0 = model.completion_hidden(ctx, torch.arange(3), comp, mask)
    cached = list(ctx.vit_features)
    assert [f is None for f in cached] == [False, True, False]  # the second prompt has no image
    assert not any(f.requires_grad for f in cached if f is not None)
    with torch.no_grad():
        model.completion_hidden(ctx, torch.arange(3), comp, mask)
    assert all(a is b for a, b in zip(cached, ctx.vit_features))  # the second pass reused them
    h1 = model.completion_hidden(ctx, torch.arange(3), comp, mask)
    h1.sum().backward()
    torch.testing.assert_close(h1.detach(), h0)
    assert model.vision_model.embeddings.patch_embedding.weight.grad.abs().sum() > 0
    model.zero_grad(set_to_none=True)


def test_a_second_model_scores_a_context_with_its_own_vit(setup):
    # GRPO's reference scores the policy's context. Once the policy's ViT has trained the two encoders differ, so
    # the reference must not reuse the policy's cached features.
    import copy

    model, tok, prompts = setup
    ref = copy.deepcopy(model)
    with torch.no_grad():
        ref.vision_model.embeddings.patch_embedding.weight.mul_(-2.0)  # as if the policy had moved away
    comp = torch.full((3, 4), 32)
    mask = torch.ones(3, 4, dtype=torch.bool)
    ctx = model.prepare(prompts)
    with torch.no_grad():
        h_policy = model.completion_hidden(ctx, torch.arange(3), comp, mask)  # fills the policy's cache
        h_ref_shared = ref.completion_hidden(ctx, torch.arange(3), comp, mask)
        h_ref_own = ref.completion_hidden(ref.prepare(prompts), torch.arange(3), comp, mask)
    torch.testing.assert_close(h_ref_shared, h_ref_own)
    assert (h_ref_shared[0] - h_policy[0]).abs().max() > 1e-3  # the first prompt has images: they differ
    torch.testing.assert_close(h_ref_shared[1], h_policy[1])  # the second has none: same weights otherwise
    assert all(a is b for a, b in zip(ctx.vit_features, ctx.features_of(model.vision_key())))  # the policy's own


def test_a_reference_sharing_the_frozen_vit_reuses_the_policys_features(setup):
    from grpo_core.grpo import frozen_shared_copy

    model, tok, prompts = setup
    model.vision_model.requires_grad_(False)
    try:
        ref = frozen_shared_copy(model)
        assert ref.vision_model.embeddings.patch_embedding.weight is model.vision_model.embeddings.patch_embedding.weight
        assert ref.language_model.lm_head.weight is not model.language_model.lm_head.weight  # trainable: copied
        assert ref.vision_key() == model.vision_key()
        ctx = model.prepare(prompts)  # frozen: encoded here, once
        cached = list(ctx.vit_features)
        comp = torch.full((3, 4), 33)
        mask = torch.ones(3, 4, dtype=torch.bool)
        with torch.no_grad():
            h_shared = ref.completion_hidden(ctx, torch.arange(3), comp, mask)
            h_own = ref.completion_hidden(ref.prepare(prompts), torch.arange(3), comp, mask)
        torch.testing.assert_close(h_shared, h_own)
        assert not ctx.other_features and all(a is b for a, b in zip(cached, ctx.vit_features))  # no second ViT pass
    finally:
        model.vision_model.requires_grad_(True)


def test_trainable_vision_and_gradient_checkpointing_give_same_grads(setup):
    model, tok, prompts = setup
    ctx = model.prepare(prompts)
    comp = torch.full((3, 4), 31)
    mask = torch.ones(3, 4, dtype=torch.bool)
    grads = []
    for ckpt in (False, True):
        model.set_gradient_checkpointing(ckpt)
        model.zero_grad(set_to_none=True)
        model.completion_hidden(ctx, torch.arange(3), comp, mask).pow(2).sum().backward()
        grads.append({n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None})
    model.set_gradient_checkpointing(False)
    model.zero_grad(set_to_none=True)
    assert "vision_model.encoder.layers.0.attn.qkv.weight" in grads[0]  # features recomputed with grad
    assert grads[0].keys() == grads[1].keys()
    for n in grads[0]:
        assert torch.allclose(grads[0][n], grads[1][n], atol=1e-6), n


def test_sample_categorical_matches_probabilities():
    probs = torch.tensor([0.0, 0.5, 0.0, 0.3, 0.15, 0.05, 0.0])
    n = 40000
    draws = sample_categorical(probs.expand(n, -1), torch.Generator().manual_seed(0))
    freq = torch.bincount(draws, minlength=7).float() / n
    assert (freq[probs == 0] == 0).all()  # never a zero-probability token
    assert (freq - probs).abs().max() < 0.01  # 4 sigma of a binomial at p=0.5 is 0.01
    one_hot = torch.zeros(3, 7)
    one_hot[torch.arange(3), torch.tensor([0, 6, 3])] = 1.0
    assert sample_categorical(one_hot, None).tolist() == [0, 6, 3]


def test_bf16_model_samples_and_recomputes_consistently(setup):
    model, _, prompts = setup
    half, _ = _model()
    half = half.to(torch.bfloat16)
    ctx = half.prepare(prompts)
    out = half.generate(ctx, 2, SamplingParams(max_new_tokens=6, temperature=1.0), torch.Generator().manual_seed(0))
    assert out.logprobs.dtype == torch.float32 and torch.isfinite(out.logprobs).all()
    with torch.no_grad():
        h = half.completion_hidden(ctx, torch.arange(3).repeat_interleave(2), out.ids, out.mask)
        logp = torch.log_softmax((h @ half.output_embedding().T).float(), -1).gather(-1, out.ids[..., None])[..., 0]
        ref = model.completion_hidden(model.prepare(prompts), torch.arange(3).repeat_interleave(2), out.ids, out.mask)
        ref_logp = torch.log_softmax(ref @ model.output_embedding().T, -1).gather(-1, out.ids[..., None])[..., 0]
    assert (logp - out.logprobs).abs().max().item() < 0.05  # bf16 rounding only (0.011 seen)
    assert (out.logprobs - ref_logp).abs().max().item() < 0.08  # and close to the fp32 model on the same text


def _system_prompts(model: VLM, tok) -> list[VLMPrompt]:
    """Three prompts that open with the same system message: two images, none, one image."""
    n, size = model.cfg.image_tokens_per_image, model.cfg.vision.image_size
    g = torch.Generator().manual_seed(7)
    system = {"role": "system", "content": "You are a driving planner. Reason first, then plan the trajectory."}
    out = []
    for text in ("CAM_FRONT: <image>\nCAM_BACK: <image>\nkeep speed", "the car turns left and stops", "<image> go"):
        k = text.count("<image>")
        ids = encode_prompt(tok, [system, {"role": "user", "content": text}], n)
        out.append(VLMPrompt(ids, torch.randn(k, 3, size, size, generator=g) if k else None))
    return out


def test_shared_prefix_len_by_hand(setup):
    model, tok, _ = setup
    img = model.cfg.img_context_token_id
    t = lambda *xs: torch.tensor(xs)  # noqa: E731
    old = model.shared_prefix_min
    try:
        model.shared_prefix_min = 2
        assert model.shared_prefix_len([t(1, 2, 3, 4, 5), t(1, 2, 3, 9, 5)]) == 3
        assert model.shared_prefix_len([t(1, 2, 3, 4), t(1, 2, 3, 4, 5)]) == 3  # each keeps one token of its own
        assert model.shared_prefix_len([t(1, 2, img, img, 5), t(1, 2, img, img, 6)]) == 2  # stops at the image
        assert model.shared_prefix_len([t(1, 2, 3), t(1, 9, 3)]) == 0  # 1 < shared_prefix_min
        assert model.shared_prefix_len([t(1, 2, 3, 4)]) == 0  # one prompt: nothing to share
        model.shared_prefix_min = 0
        assert model.shared_prefix_len([t(1, 2, 3, 4, 5), t(1, 2, 3, 9, 5)]) == 0  # off
    finally:
        model.shared_prefix_min = old
    prompts = _system_prompts(model, tok)
    s = model.shared_prefix_len([torch.tensor(p.input_ids) for p in prompts])
    user = tok.encode("<|im_start|>user\n")
    assert s == prompts[0].input_ids.index(user[0], 1) + len(user)  # the system turn and "<|im_start|>user\n"
    assert s >= model.shared_prefix_min


def test_generation_with_a_shared_system_turn_equals_each_prompt_alone(setup):
    """The prefill runs the shared system turn once for the batch; greedy text and log-probs as each prompt alone
    (one prompt shares nothing) and as with sharing turned off."""
    model, tok, _ = setup
    prompts = _system_prompts(model, tok)
    ctx = model.prepare(prompts)
    assert model.shared_prefix_len(ctx.input_ids) > 0  # the batch takes the shared path
    params = SamplingParams(max_new_tokens=12, greedy=True)
    group = model.generate(ctx, 2, params)
    model.shared_prefix_min = 0
    try:
        unshared = model.generate(model.prepare(prompts), 2, params)
    finally:
        model.shared_prefix_min = 8
    assert torch.equal(group.ids, unshared.ids)
    assert (group.logprobs - unshared.logprobs).abs().max().item() < 1e-5
    for p, prompt in enumerate(prompts):
        alone = model.generate(model.prepare([prompt]), 1, params)
        assert torch.equal(group.ids[2 * p], alone.ids[0]) and torch.equal(group.ids[2 * p + 1], alone.ids[0]), p
        assert torch.allclose(group.logprobs[2 * p], alone.logprobs[0], atol=1e-5)
    assert not torch.equal(group.ids[0], group.ids[2])  # different prompts, different text


def test_shared_prefix_equals_full_forward_and_unshared_grads(setup):
    """The system prompt run once per batch: hidden states as a plain forward of each prompt + completion, and, in
    float64 (in float32 rounding alone moves the embedding gradients by about 2 %), the same gradients as with
    sharing turned off."""
    model, tok, _ = setup
    prompts = _system_prompts(model, tok)
    g = torch.Generator().manual_seed(9)
    rows = torch.tensor([2, 0, 1, 0])
    comp = torch.randint(20, tok.vocab_size, (4, 6), generator=g)
    mask = torch.ones(4, 6, dtype=torch.bool)
    mask[1, 4:] = False
    with torch.no_grad():
        h = model.completion_hidden(model.prepare(prompts), rows, comp, mask)
        for b, p in enumerate(rows.tolist()):
            t = int(mask[b].sum())
            ids = torch.tensor(prompts[p].input_ids + comp[b, :t].tolist())[None]
            full = model.hidden_states(ids, pixel_values=prompts[p].pixel_values)[0]
            n = len(prompts[p].input_ids)
            assert (h[b, :t] - full[n - 1 : n - 1 + t]).abs().max().item() < 1e-5, b
    m64 = _model()[0].double().train()
    p64 = [VLMPrompt(p.input_ids, None if p.pixel_values is None else p.pixel_values.double()) for p in prompts]
    grads = []
    for share_min in (8, 0):
        m64.zero_grad(set_to_none=True)
        m64.shared_prefix_min = share_min
        out = m64.completion_hidden(m64.prepare(p64), rows, comp, mask)
        (out * mask[..., None]).pow(2).sum().backward()
        grads.append({k: p.grad.clone() for k, p in m64.named_parameters() if p.grad is not None})
    assert grads[0].keys() == grads[1].keys() and "language_model.model.embed_tokens.weight" in grads[0]
    for k in grads[0]:
        torch.testing.assert_close(grads[0][k], grads[1][k], atol=1e-9, rtol=1e-7, msg=k)
