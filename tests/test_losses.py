"""GRPO math against values worked out by hand, TRL's formulas written out, and a naive log-softmax."""

import math

import pytest
import torch

from grpo_core.logprobs import completion_logprobs, token_logprobs
from grpo_core.losses import (
    aggregate_loss,
    clipped_surrogate,
    group_advantages,
    grpo_token_loss,
    k3_kl,
    log_ratio,
    loss_denominator,
)

# ---- advantages --------------------------------------------------------------------------------------------


def test_group_advantages_hand_values_and_all_equal_group():
    # group 1: [1, 2, 3, 4], mean 2.5, Bessel var = (2.25 + 0.25 + 0.25 + 2.25) / 3 = 5/3
    # group 2: all 0.7 -> advantage exactly 0 and flagged (no signal)
    r = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.7, 0.7, 0.7, 0.7])
    adv, zero = group_advantages(r, 4, eps=1e-4)
    d = math.sqrt(5 / 3) + 1e-4
    expected = [-1.5 / d, -0.5 / d, 0.5 / d, 1.5 / d, 0.0, 0.0, 0.0, 0.0]
    assert adv.tolist() == pytest.approx(expected, abs=1e-6)
    assert zero.tolist() == [False, True]
    assert (adv[4:] == 0).all()  # exactly zero, not round-off from 0.7 - mean(0.7 x 4)


def test_group_advantages_mean_only_and_batch_scale():
    r = torch.tensor([0.0, 1.0, 1.0, 3.0])  # two groups of 2: means 0.5 and 2
    adv_none, _ = group_advantages(r, 2, scale="none")
    assert adv_none.tolist() == pytest.approx([-0.5, 0.5, -1.0, 1.0])
    # batch std (Bessel over all 4): mean 1.25, var = (1.5625 + 0.0625 + 0.0625 + 3.0625) / 3 = 4.75 / 3
    s = math.sqrt(4.75 / 3)
    adv_b, _ = group_advantages(r, 2, scale="batch", eps=0.0)
    assert adv_b.tolist() == pytest.approx([-0.5 / s, 0.5 / s, -1.0 / s, 1.0 / s], rel=1e-6)
    adv_b2, _ = group_advantages(r, 2, scale="batch", eps=0.0, batch_std=2.0)  # std from all ranks
    assert adv_b2.tolist() == pytest.approx([-0.25, 0.25, -0.5, 0.5])


def test_group_advantages_std_floor_bounds_near_constant_group():
    r = torch.tensor([1.0, 1.0, 1.0, 1.0 + 1e-6])
    adv, zero = group_advantages(r, 4, eps=1e-4)
    assert not zero.any()
    assert adv.abs().max() <= 1e-6 / 1e-4  # |A| <= |r - mean| / eps


def test_group_advantages_strata_hand_values():
    # one group of 6: strata [a, a, b, b, b, c]. Baselines: a 1.5, b 6, c its own value (alone -> exactly 0).
    # The scale stays the whole group's Bessel std.
    r = torch.tensor([1.0, 2.0, 4.0, 6.0, 8.0, 3.0])
    strata = torch.tensor([0, 0, 1, 1, 1, 7])
    adv, zero = group_advantages(r, 6, eps=1e-4, strata=strata)
    m = sum(r.tolist()) / 6
    d = math.sqrt(sum((x - m) ** 2 for x in r.tolist()) / 5) + 1e-4
    assert adv.tolist() == pytest.approx([-0.5 / d, 0.5 / d, -2 / d, 0.0, 2 / d, 0.0], abs=1e-6)
    assert adv[5] == 0.0 and not zero.any()
    # each stratum's advantages sum to zero: no first-order push between strata
    for k in (0, 1):
        assert float(adv[strata == k].sum()) == pytest.approx(0.0, abs=1e-6)


def test_group_advantages_strata_one_stratum_is_plain_grpo_and_groups_are_separate():
    r = torch.tensor([1.0, 2.0, 3.0, 4.0, 0.0, 5.0, 1.0, 2.0])
    plain, _ = group_advantages(r, 4)
    same, _ = group_advantages(r, 4, strata=torch.full((8,), 3))
    assert same.tolist() == pytest.approx(plain.tolist(), abs=1e-6)
    # stratum ids are compared within a group only: group 2 reusing group 1's ids changes nothing across groups
    split, _ = group_advantages(r, 4, strata=torch.tensor([0, 0, 1, 1, 0, 0, 1, 1]), scale="none")
    assert split.tolist() == pytest.approx([-0.5, 0.5, -0.5, 0.5, -2.5, 2.5, -0.5, 0.5])
    with pytest.raises(ValueError, match="strata must be"):
        group_advantages(r, 4, strata=torch.zeros(4, dtype=torch.long))


def test_group_advantages_median_baseline_hand_values():
    # group 1 [1, 1, 1, -5]: median 1 -> the bad rollout alone is pushed down (a mean baseline, -0.5, would lift the
    # other three by 1.5 each). group 2 [1, 2, 3, 10]: even count -> the mean of the two middle ones, 2.5.
    # Scale: each group's Bessel std, as with the mean.
    r = torch.tensor([1.0, 1.0, 1.0, -5.0, 1.0, 2.0, 3.0, 10.0])
    adv, zero = group_advantages(r, 4, scale="group", eps=0.0, baseline="median")
    s1, s2 = math.sqrt(27 / 3), math.sqrt(50 / 3)  # squared deviations from the means -0.5 and 4: 4 * 2.25 + 30.25; 50
    assert adv.tolist() == pytest.approx([0, 0, 0, -6 / s1, -1.5 / s2, -0.5 / s2, 0.5 / s2, 7.5 / s2], abs=1e-6)
    assert not zero.any()
    odd, _ = group_advantages(torch.tensor([0.0, 1.0, 5.0]), 3, scale="none", baseline="median")  # median 1
    assert odd.tolist() == pytest.approx([-1.0, 0.0, 4.0])
    # with strata: each row's stratum median. [a, a, a, b, b, c]: a = [1, 2, 9] -> 2, b = [4, 5] -> 4.5, c alone -> 0
    r = torch.tensor([1.0, 2.0, 9.0, 4.0, 5.0, 3.0])
    adv, _ = group_advantages(r, 6, scale="none", strata=torch.tensor([0, 0, 0, 1, 1, 2]), baseline="median")
    assert adv.tolist() == pytest.approx([-1.0, 0.0, 7.0, -0.5, 0.5, 0.0])
    # a group whose rewards are all equal still gets exactly 0
    flat, zero = group_advantages(torch.full((4,), 0.3), 4, baseline="median")
    assert (flat == 0).all() and zero.all()
    with pytest.raises(ValueError, match="baseline must be one of"):
        group_advantages(r, 6, baseline="mode")


def test_group_advantages_rejects_bad_shapes():
    with pytest.raises(ValueError, match="group_size"):
        group_advantages(torch.ones(4), 1)
    with pytest.raises(ValueError, match=r"\[P \* 3\]"):
        group_advantages(torch.ones(4), 3)


# ---- ratio, clip, KL ---------------------------------------------------------------------------------------


def test_clipped_surrogate_hand_values_both_sides():
    # one row per case, one token each; ratio = exp(logp - old)
    old = torch.zeros(4, 1)
    logp = torch.log(torch.tensor([[1.5], [0.5], [1.5], [0.5]]))
    adv = torch.tensor([1.0, -1.0, -1.0, 1.0])
    loss, low, high = clipped_surrogate(logp, old, adv, eps_low=0.2, eps_high=0.2)
    # rho 1.5, A +1: min(1.5, 1.2) = 1.2 -> loss -1.2, clipped high
    # rho 0.5, A -1: min(-0.5, -0.8) = -0.8 -> loss 0.8, clipped low
    # rho 1.5, A -1: min(-1.5, -1.2) = -1.5 -> loss 1.5, not clipped (pessimistic side)
    # rho 0.5, A +1: min(0.5, 0.8) = 0.5 -> loss -0.5, not clipped
    assert loss.squeeze(1).tolist() == pytest.approx([-1.2, 0.8, 1.5, -0.5], abs=1e-6)
    assert low.squeeze(1).tolist() == [False, True, False, False]
    assert high.squeeze(1).tolist() == [True, False, False, False]
    # DAPO's asymmetric clip: upper 1 + 0.28
    loss2, _, _ = clipped_surrogate(logp, old, adv, eps_low=0.2, eps_high=0.28)
    assert loss2[0, 0].item() == pytest.approx(-1.28, abs=1e-6)
    # gradient is zero exactly where clipped, -A * rho elsewhere
    lp = logp.clone().requires_grad_(True)
    clipped_surrogate(lp, old, adv)[0].sum().backward()
    assert lp.grad.squeeze(1).tolist() == pytest.approx([0.0, 0.0, 1.5, -0.5], abs=1e-6)


def test_clipped_surrogate_per_token_advantages():
    # the four cases of the test above as one row of four tokens, each with its own advantage
    old = torch.zeros(1, 4)
    logp = torch.log(torch.tensor([[1.5, 0.5, 1.5, 0.5]]))
    adv = torch.tensor([[1.0, -1.0, -1.0, 1.0]])  # [B, T]
    loss, low, high = clipped_surrogate(logp, old, adv)
    assert loss[0].tolist() == pytest.approx([-1.2, 0.8, 1.5, -0.5], abs=1e-6)
    assert low[0].tolist() == [False, True, False, False] and high[0].tolist() == [True, False, False, False]
    # a [B] advantage is the same as that value on every token of its row
    rows = torch.tensor([0.7, -0.3])
    lp2, old2 = torch.log(torch.tensor([[1.1, 0.9, 1.3], [0.7, 1.0, 1.4]])), torch.zeros(2, 3)
    a, _, _ = clipped_surrogate(lp2, old2, rows)
    b, _, _ = clipped_surrogate(lp2, old2, rows[:, None].expand(2, 3))
    assert torch.equal(a, b)


def test_log_ratio_is_clamped_before_exp():
    lr = log_ratio(torch.tensor([100.0, -100.0]), torch.zeros(2), clamp=20.0)
    assert lr.tolist() == [20.0, -20.0]
    loss, _, _ = clipped_surrogate(torch.tensor([[100.0]]), torch.zeros(1, 1), torch.tensor([-1.0]))
    assert torch.isfinite(loss).all() and loss.item() == pytest.approx(math.exp(20.0), rel=1e-5)


def test_k3_kl_hand_values():
    # p = 0.5, p_ref = 0.25: ref/p = 0.5 -> 0.5 - ln 0.5 - 1 = 0.193147...
    kl = k3_kl(torch.log(torch.tensor([0.5, 0.3])), torch.log(torch.tensor([0.25, 0.3])))
    assert kl.tolist() == pytest.approx([0.5 - math.log(0.5) - 1.0, 0.0], abs=1e-6)


def test_grpo_token_loss_combines_surrogate_and_beta_kl():
    logp = torch.log(torch.tensor([[0.5, 0.6]]))
    old = torch.log(torch.tensor([[0.5, 0.4]]))  # ratios 1.0 and 1.5
    ref = torch.log(torch.tensor([[0.25, 0.6]]))
    mask = torch.tensor([[True, True]])
    loss, sums = grpo_token_loss(logp, old, ref, torch.tensor([2.0]), mask, beta=0.1, eps_low=0.2, eps_high=0.2)
    kl0 = 0.5 - math.log(0.5) - 1.0
    # token 0: -(1.0 * 2) + 0.1 * kl0; token 1: ratio 1.5 clipped to 1.2 -> -2.4 + 0.1 * 0
    assert loss.squeeze(0).tolist() == pytest.approx([-2.0 + 0.1 * kl0, -2.4], abs=1e-6)
    assert sums["kl"].item() == pytest.approx(kl0, abs=1e-6)
    assert sums["clip_high"].item() == 1.0 and sums["clip_low"].item() == 0.0 and sums["tokens"].item() == 2.0


def test_kl_weight_scales_the_kl_term_token_by_token_and_not_the_metric():
    logp = torch.log(torch.tensor([[0.5, 0.6, 0.3]]))
    ref = torch.log(torch.tensor([[0.25, 0.3, 0.3]]))
    old = logp.detach()
    mask = torch.tensor([[True, True, True]])
    kl = [r / p - math.log(r / p) - 1.0 for p, r in ((0.5, 0.25), (0.6, 0.3), (0.3, 0.3))]  # k3, by hand
    w = torch.tensor([[1.0, 30.0, 5.0]])
    loss, sums = grpo_token_loss(logp, old, ref, torch.tensor([0.5]), mask, beta=0.1, kl_weight=w)
    assert loss.squeeze(0).tolist() == pytest.approx([-0.5 + 0.1 * kl[0], -0.5 + 3.0 * kl[1], -0.5], abs=1e-6)
    assert sums["kl"].item() == pytest.approx(sum(kl), abs=1e-6)  # the logged KL stays unweighted
    plain, _ = grpo_token_loss(logp, old, ref, torch.tensor([0.5]), mask, beta=0.1)
    ones, _ = grpo_token_loss(logp, old, ref, torch.tensor([0.5]), mask, beta=0.1, kl_weight=torch.ones(1, 3))
    assert torch.equal(plain, ones)


def test_kl_ratio_correction_multiplies_the_kl_term_by_the_ratio_with_its_gradient():
    # p = 0.5, p_ref = 0.25: k3 = 0.5 - ln 0.5 - 1; d k3 / d logp = 1 - p_ref / p = 0.5
    k3 = 0.5 - math.log(0.5) - 1.0
    ref = torch.log(torch.tensor([[0.25, 0.25]]))
    mask = torch.tensor([[True, True]])
    for old_p, ratio in ((0.5, 1.0), (0.25, 2.0)):  # on-policy, and a token the policy has doubled
        grads = []
        for corrected in (False, True):
            logp = torch.log(torch.tensor([[0.5, 0.5]])).requires_grad_()
            old = torch.log(torch.tensor([[old_p, old_p]]))
            loss, sums = grpo_token_loss(logp, old, ref, torch.tensor([0.0]), mask, beta=1.0,
                                         kl_ratio_correction=corrected)  # A = 0: the KL term alone
            assert loss.squeeze(0).tolist() == pytest.approx([k3 * (ratio if corrected else 1.0)] * 2, abs=1e-6)
            assert sums["kl"].item() == pytest.approx(2 * k3, abs=1e-6)  # the logged KL is k3 either way
            loss.sum().backward()
            grads.append(logp.grad[0, 0].item())
        # d(rho * k3) = rho * (k3 + d k3): even on-policy (rho = 1) the correction adds k3 to the gradient
        assert grads == pytest.approx([0.5, ratio * (k3 + 0.5)], abs=1e-6)


# ---- aggregation -------------------------------------------------------------------------------------------


def test_aggregation_hand_values():
    loss = torch.tensor([[1.0, 2.0, 3.0, 99.0], [4.0, float("nan"), 99.0, 99.0]])  # masked junk must not leak
    mask = torch.tensor([[True, True, True, False], [True, False, False, False]])
    n_seq, n_tok, max_len = 2, 4, 4
    # grpo: mean of per-sequence token means = (2 + 4) / 2 = 3
    assert aggregate_loss(loss, mask, "grpo", loss_denominator("grpo", n_seq, n_tok, max_len)).item() == 3.0
    # dapo: token mean = 10 / 4
    assert aggregate_loss(loss, mask, "dapo", loss_denominator("dapo", n_seq, n_tok, max_len)).item() == 2.5
    # dr_grpo: 10 / (2 sequences * 4 max tokens)
    assert aggregate_loss(loss, mask, "dr_grpo", loss_denominator("dr_grpo", n_seq, n_tok, max_len)).item() == 1.25
    with pytest.raises(ValueError, match="loss_type"):
        loss_denominator("bnpo", 1, 1, 1)


@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo"])
def test_aggregation_matches_trl_formulas_and_splits_exactly(loss_type):
    g = torch.Generator().manual_seed(0)
    b, t = 12, 7
    per_tok = torch.randn(b, t, generator=g, dtype=torch.float64)
    lengths = torch.randint(1, t + 1, (b,), generator=g)
    mask = torch.arange(t)[None] < lengths[:, None]
    m = mask.double()
    # huggingface/trl grpo_trainer.py, one device, one micro-batch
    trl = {
        "grpo": ((per_tok * m).sum(-1) / m.sum(-1).clamp(min=1.0)).mean(),
        "dapo": (per_tok * m).sum() / m.sum(),
        "dr_grpo": (per_tok * m).sum() / (b * t),
    }[loss_type]
    denom = loss_denominator(loss_type, b, int(mask.sum()), t)
    full = aggregate_loss(per_tok, mask, loss_type, denom)
    assert full.item() == pytest.approx(trl.item(), abs=1e-12)
    # micro-batches (uneven) and "ranks" share one global denominator: their parts sum to the full loss
    parts = sum(aggregate_loss(per_tok[s], mask[s], loss_type, denom) for s in (slice(0, 5), slice(5, 6), slice(6, 12)))
    assert parts.item() == pytest.approx(full.item(), abs=1e-12)


# ---- chunked log-probs -------------------------------------------------------------------------------------


def _naive_logprobs(hidden, weight, ids, temperature):
    logits = (hidden @ weight.t()).double() / temperature  # the [B, T, V] tensor the real code avoids
    lp = torch.log_softmax(logits, dim=-1)
    return lp.gather(-1, ids[..., None]).squeeze(-1), -(lp.exp() * lp).sum(-1)


def _leaf(g: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.randn(*shape, generator=g, dtype=torch.float64, requires_grad=True)


def _assert_same_grads(lp, ref_lp, mask, hidden, weight, g):
    """The gradients of an arbitrary weighting of the log-probs match autograd through the naive version."""
    w = torch.randn(lp.shape, generator=g, dtype=torch.float64)
    gh, gw = torch.autograd.grad((lp * w).sum(), (hidden, weight))
    rh, rw = torch.autograd.grad((torch.where(mask, ref_lp, 0.0) * w).sum(), (hidden, weight))
    assert torch.allclose(gh, rh, atol=1e-10) and torch.allclose(gw, rw, atol=1e-10)


@pytest.mark.parametrize("chunk", [1, 3, 1000])
def test_completion_logprobs_match_naive_log_softmax(chunk):
    g = torch.Generator().manual_seed(1)
    b, t, h, v = 3, 5, 8, 17
    hidden, weight = _leaf(g, b, t, h), _leaf(g, v, h)
    ids = torch.randint(0, v, (b, t), generator=g)
    mask = torch.arange(t)[None] < torch.tensor([5, 2, 4])[:, None]
    lp, ent = completion_logprobs(hidden, weight, ids, mask, temperature=0.9, chunk=chunk)
    ref_lp, ref_ent = _naive_logprobs(hidden, weight, ids, 0.9)
    assert torch.allclose(lp[mask], ref_lp[mask], atol=1e-12) and (lp[~mask] == 0).all()
    assert torch.allclose(ent[mask], ref_ent[mask], atol=1e-12)
    # gradients of an arbitrary weighting against autograd through the naive version
    _assert_same_grads(lp, ref_lp, mask, hidden, weight, g)


@pytest.mark.parametrize("chunk", [1, 4, 1000])
def test_masked_completion_logprobs_match_a_naive_masked_softmax(chunk):
    # A grammar-constrained policy: each token's state forbids some of the vocabulary (never the token drawn).
    g = torch.Generator().manual_seed(3)
    b, t, h, v, n_states = 3, 6, 8, 11, 4
    hidden, weight = _leaf(g, b, t, h), _leaf(g, v, h)
    allowed = torch.rand(n_states, v, generator=g) < 0.5
    allowed[0] = True  # state 0 allows everything, as free text does
    states = torch.randint(0, n_states, (b, t), generator=g)
    ids = torch.stack([torch.multinomial(allowed[s].double(), 1, generator=g).squeeze(-1) for s in states.view(-1)])
    ids = ids.view(b, t)
    mask = torch.arange(t)[None] < torch.tensor([6, 3, 5])[:, None]
    lp, ent = completion_logprobs(hidden, weight, ids, mask, 0.8, chunk, allowed, states)
    logits = ((hidden @ weight.t()) / 0.8).masked_fill(~allowed[states], float("-inf"))  # [b, t, v]
    ref = torch.log_softmax(logits, dim=-1)
    ref_lp = ref.gather(-1, ids[..., None]).squeeze(-1)
    ref_ent = -(ref.exp() * ref.masked_fill(~allowed[states], 0.0)).sum(-1)
    assert torch.allclose(lp[mask], ref_lp[mask], atol=1e-12) and (lp[~mask] == 0).all()
    assert torch.allclose(ent[mask], ref_ent[mask], atol=1e-12) and ent.isfinite().all()
    plain, _ = completion_logprobs(hidden, weight, ids, mask, 0.8, chunk)
    assert (lp[mask] > plain[mask] + 1e-6).any()  # the mask moved mass onto the allowed tokens
    _assert_same_grads(lp, ref_lp, mask, hidden, weight, g)
    with pytest.raises(ValueError, match="go together"):
        token_logprobs(hidden[0].detach(), weight.detach(), ids[0], 1.0, 4, allowed, None)


@pytest.mark.parametrize("chunk", [1, 4, 1000])
def test_per_token_temperature_matches_a_naive_softmax_row_by_row(chunk):
    # grammar_temperature: tokens inside a grammar's block take their own temperature. Each row's log-prob and
    # gradient must be those of softmax(z / its own T), here against the naive [B, T, V] version with T per token.
    g = torch.Generator().manual_seed(5)
    b, t, h, v = 3, 6, 8, 13
    hidden, weight = _leaf(g, b, t, h), _leaf(g, v, h)
    ids = torch.randint(0, v, (b, t), generator=g)
    mask = torch.arange(t)[None] < torch.tensor([6, 2, 5])[:, None]
    temps = torch.where(torch.rand(b, t, generator=g) < 0.5, 0.3, 0.9).double()  # [b, t]
    lp, ent = completion_logprobs(hidden, weight, ids, mask, temps, chunk)
    logits = (hidden @ weight.t()) / temps[..., None]  # [b, t, v]
    ref = torch.log_softmax(logits, dim=-1)
    ref_lp = ref.gather(-1, ids[..., None]).squeeze(-1)
    assert torch.allclose(lp[mask], ref_lp[mask], atol=1e-12) and (lp[~mask] == 0).all()
    assert torch.allclose(ent[mask], -(ref.exp() * ref).sum(-1)[mask], atol=1e-12)
    at_09, _ = completion_logprobs(hidden, weight, ids, mask, 0.9, chunk)
    low = mask & (temps < 0.5)
    assert (lp[low] - at_09[low]).abs().max() > 1e-3  # the per-token temperature is used, not the scalar
    _assert_same_grads(lp, ref_lp, mask, hidden, weight, g)
    tgt, t_row = ids[0], temps[0]
    assert torch.autograd.gradcheck(lambda h, w: token_logprobs(h, w, tgt, t_row, chunk)[0],
                                    (hidden[0].detach().requires_grad_(), weight.detach().requires_grad_()))
    with pytest.raises(ValueError, match="per-token temperature must be"):
        completion_logprobs(hidden, weight, ids, mask, temps[:, :3], chunk)
    with pytest.raises(ValueError, match="> 0 on every token"):
        token_logprobs(hidden[0], weight, tgt, torch.zeros(t, dtype=torch.float64), chunk)


def test_token_logprobs_gradcheck_and_fp32_dtype():
    g = torch.Generator().manual_seed(2)
    h = torch.randn(6, 4, generator=g, dtype=torch.float64, requires_grad=True)
    w = torch.randn(9, 4, generator=g, dtype=torch.float64, requires_grad=True)
    tgt = torch.randint(0, 9, (6,), generator=g)
    assert torch.autograd.gradcheck(lambda h, w: token_logprobs(h, w, tgt, 0.7, 4)[0], (h, w))
    lp, _ = token_logprobs(h.detach().bfloat16(), w.detach().float(), tgt, 1.0, 4)
    assert lp.dtype == torch.float32  # bf16 hidden states still give fp32 log-probs


def test_completion_logprobs_rejects_mismatched_shapes():
    with pytest.raises(ValueError, match="agree"):
        completion_logprobs(torch.zeros(2, 3, 4), torch.zeros(5, 4), torch.zeros(2, 4, dtype=torch.long),
                            torch.ones(2, 4, dtype=torch.bool))
    with pytest.raises(ValueError, match="temperature"):
        token_logprobs(torch.zeros(2, 4), torch.zeros(5, 4), torch.zeros(2, dtype=torch.long), 0.0)
