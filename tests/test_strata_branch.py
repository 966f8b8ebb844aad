"""What strata do and do not hold fixed, on the branch alone: free logits for the token that chooses the stratum.

A stratum that opens with one label token keeps its probability under within-stratum GRPO. A stratum whose first
token also carries a choice inside it gains probability when the better choice is rewarded: the update raises the
rewarded opening's logit and lowers the others', so their log-sum-exp, the stratum's share, rises. This is why
generator 1.4 gives the short CoT a label of its own (`data.cot.short_cot`)."""

import torch

from grpo_core.losses import group_advantages

P, G, LR, STEPS = 8, 6, 0.05, 200
P_OPEN = torch.tensor([0.5, 0.3, 0.1, 0.05, 0.05])  # token 0 opens the "long" stratum; 1..4 open "short" ones


def _p_long_after_training(labelled: bool, seed: int) -> float:
    """Token 0 opens the long stratum; in the short one the reward is 1 for opening 1 and 0 for the others, and in
    the long one it is noise. Unlabelled, the short openings are themselves the branch tokens; labelled, one label
    token per stratum comes first and the short openings are drawn after it, from their own logits."""
    g = torch.Generator().manual_seed(seed)
    branch = P_OPEN.log().requires_grad_()  # [5]; labelled: logit 0 is the long label, the LSE of 1..4 the short
    inner = (P_OPEN[1:] / P_OPEN[1:].sum()).log().requires_grad_()  # [4]: the short openings after the label
    for _ in range(STEPS):
        if labelled:
            mode_logp = torch.stack([branch[0], torch.logsumexp(branch[1:], 0)]).log_softmax(0)  # [2]
            short = torch.multinomial(mode_logp.exp().detach().expand(P, 2), G, True, generator=g) == 1
            opening = torch.multinomial(inner.softmax(0).detach().expand(P * G, 4), 1, True, generator=g).view(P, G)
            logp = torch.where(short, mode_logp[1] + inner.log_softmax(0)[opening], mode_logp[0])
            opening = opening + 1
        else:
            opening = torch.multinomial(branch.softmax(0).detach().expand(P, 5), G, True, generator=g)
            short = opening != 0
            logp = branch.log_softmax(0)[opening]
        reward = torch.where(short, (opening == 1).float(), torch.rand(P, G, generator=g))
        adv, _ = group_advantages(reward.reshape(-1), G, strata=short.reshape(-1).long())
        loss = -(adv.view(P, G) * logp).mean()
        branch.grad = inner.grad = None
        loss.backward()
        with torch.no_grad():
            for t in (branch, inner):
                if t.grad is not None:
                    t -= LR * t.grad
    with torch.no_grad():
        return torch.stack([branch[0], torch.logsumexp(branch[1:], 0)]).softmax(0)[0].item()


def test_strata_hold_a_labelled_branch_but_not_one_that_also_carries_the_choice():
    unlabelled = [_p_long_after_training(False, s) for s in range(4)]
    labelled = [_p_long_after_training(True, s) for s in range(4)]
    assert max(unlabelled) < 0.35, unlabelled  # from 0.5: the short stratum took probability
    assert max(abs(p - 0.5) for p in labelled) < 1e-4, labelled  # each stratum's advantages sum to zero
