"""Gradient accumulation: GA = 1 and GA = 4 give the same gradient, and both equal a naive full-vocab reference
(TRL's per-token loss and normalisation written out on [B, T, V] logits), for every aggregation."""

import pytest
import torch

from grpo_core.config import GRPOConfig
from grpo_core.grpo import grpo_update
from grpo_core.losses import loss_denominator
from grpo_core.metrics import Sums
from grpo_core.rollout import RolloutBatch
from grpo_core.toy import ToyConfig, ToyPolicy

P, G, TC, TEMP = 4, 2, 6, 0.9


def _setup(seed=0):
    torch.manual_seed(seed)
    policy = ToyPolicy(ToyConfig(vocab_size=29, dim=16, n_layers=2, n_heads=2))
    g = torch.Generator().manual_seed(seed)
    prompts = torch.randint(1, 29, (P, 3), generator=g)
    ids = torch.randint(1, 29, (P * G, TC), generator=g)
    lengths = torch.tensor([6, 1, 4, 6, 2, 5, 3, 6])
    mask = torch.arange(TC)[None] < lengths[:, None]
    ids = torch.where(mask, ids, torch.zeros_like(ids))
    adv = torch.randn(P * G, generator=g)
    ctx = policy.prepare(prompts.tolist())
    with torch.no_grad():  # stale policies: perturbed log-probs so ratios spread over the clip range
        logp = _naive_token_logp(policy, ctx, ids)
        old = torch.where(mask, logp + 0.3 * torch.randn(logp.shape, generator=g), 0.0)
        ref = torch.where(mask, logp + 0.3 * torch.randn(logp.shape, generator=g), 0.0)
    b = RolloutBatch(torch.arange(P * G) // G, ids, mask, mask, adv, old, ref)
    return policy, ctx, b


def _naive_token_logp(policy, ctx, ids):
    prompt = ctx["ids"].repeat_interleave(G, dim=0)
    h = policy.hidden(torch.cat((prompt, ids), dim=1))[:, prompt.shape[1] - 1 : -1]
    logits = policy.head(h).double() / TEMP  # [B, T, V]
    return torch.log_softmax(logits, dim=-1).gather(-1, ids[..., None]).squeeze(-1).float()


def _grads(policy):
    return torch.cat([p.grad.reshape(-1) for p in policy.parameters() if p.grad is not None])


@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo"])
def test_ga1_equals_ga4_equals_naive_reference(loss_type):
    policy, ctx, b = _setup()
    cfg = GRPOConfig(loss_type=loss_type, temperature=TEMP, beta=0.04, epsilon=0.2, epsilon_high=0.28,
                     max_new_tokens=TC, group_size=G)
    denom = loss_denominator(loss_type, P * G, int(b.loss_mask.sum()), TC)
    grads = {}
    for micro in (P * G, 2):  # GA = 1, GA = 4
        policy.zero_grad(set_to_none=True)
        cfg.micro_batch_size = micro
        assert not grpo_update(policy, ctx, b, cfg, denom, Sums())
        grads[micro] = _grads(policy)
    assert (grads[P * G] - grads[2]).abs().max().item() < 1e-6

    # naive reference: full log-softmax, TRL per-token loss and normalisation on the whole batch
    policy.zero_grad(set_to_none=True)
    logp = _naive_token_logp(policy, ctx, b.ids)
    m = b.loss_mask.float()
    coef1 = torch.exp(logp - b.old_logp)
    coef2 = coef1.clamp(1 - 0.2, 1 + 0.28)
    a = b.advantages[:, None]
    kl = torch.exp(b.ref_logp - logp) - (b.ref_logp - logp) - 1
    per_tok = -torch.min(coef1 * a, coef2 * a) + 0.04 * kl
    loss = {
        "grpo": ((per_tok * m).sum(-1) / m.sum(-1).clamp(min=1)).mean(),
        "dapo": (per_tok * m).sum() / m.sum(),
        "dr_grpo": (per_tok * m).sum() / (P * G * TC),
    }[loss_type]
    loss.backward()
    ref = _grads(policy)
    assert ref.abs().max() > 1e-3  # a real gradient, not zeros on both sides
    assert (grads[2] - ref).abs().max().item() < 1e-6


def test_on_policy_mu1_ratio_is_exactly_one():
    policy, ctx, b = _setup(seed=3)
    b.old_logp = None  # mu == 1 path: old = logp.detach()
    cfg = GRPOConfig(loss_type="grpo", temperature=TEMP, beta=0.0, max_new_tokens=TC, group_size=G, micro_batch_size=3)
    sums = Sums()
    grpo_update(policy, ctx, b, cfg, float(P * G), sums)
    assert sums.s["train/clip_low"] == 0 and sums.s["train/clip_high"] == 0
    # the loss is -mean_seq(mean_tok(A * 1)) exactly
    m = b.loss_mask.float()
    expected = -(b.advantages * (m.sum(1) / m.sum(1))).mean().item()
    assert sums.s["train/loss"] == pytest.approx(expected, abs=1e-6)


def test_gradient_checkpointing_gives_same_gradient():
    policy, ctx, b = _setup(seed=4)
    cfg = GRPOConfig(loss_type="dapo", temperature=TEMP, max_new_tokens=TC, group_size=G, micro_batch_size=4)
    denom = float(b.loss_mask.sum())
    out = []
    for flag in (False, True):
        policy.zero_grad(set_to_none=True)
        policy.set_gradient_checkpointing(flag)
        grpo_update(policy, ctx, b, cfg, denom, Sums())
        out.append(_grads(policy))
    assert (out[0] - out[1]).abs().max().item() < 1e-6
