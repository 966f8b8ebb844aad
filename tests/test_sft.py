"""SFT through the policy path: the loss is cross-entropy on completion (assistant) tokens only, token-mean over
the step; it does not depend on the micro-batch size; it learns; bad examples fail with the example index."""

import pytest
import torch
import torch.nn.functional as F

from grpo_core.config import SFTConfig
from grpo_core.dist import DistEnv
from grpo_core.sft import pad_completions, sft_train
from grpo_core.toy import ToyConfig, ToyPolicy


def copy_examples(n=8, seed=0):
    """prompt [1, a, b, c] -> completion [a, b, c, 2]: the model must copy the prompt and stop."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        body = torch.randint(3, 20, (3,), generator=g).tolist()
        out.append(([1, *body], [*body[: 1 + i % 3], 2]))  # completions of 2..4 tokens
    return out


def _cfg(**kw):
    base = dict(steps=1, batch_size=8, micro_batch_size=8, lr=3e-3, progress=False, device="cpu", max_grad_norm=0.0)
    base.update(kw)
    return SFTConfig(**base)


def _reference_ce(policy, examples):
    """Cross-entropy on the completion tokens from full-sequence logits, token mean over the batch."""
    nll, n = 0.0, 0
    for prompt, comp in examples:
        seq = torch.tensor([prompt + comp])
        logits = policy.head(policy.hidden(seq))[0, len(prompt) - 1 : -1]  # positions predicting comp tokens
        nll += F.cross_entropy(logits.double(), torch.tensor(comp), reduction="sum").item()
        n += len(comp)
    return nll / n


def test_sft_loss_is_completion_only_cross_entropy():
    torch.manual_seed(0)
    policy = ToyPolicy()
    ex = copy_examples()
    with torch.no_grad():
        expected = _reference_ce(policy, ex)
    hist = sft_train(policy, ex, _cfg(), env=DistEnv())
    assert hist[0]["train/loss"] == pytest.approx(expected, rel=1e-6)
    assert hist[0]["train/tokens"] == sum(len(c) for _, c in ex)


def test_sft_micro_batch_size_does_not_change_the_step():
    ex = copy_examples()
    finals = []
    for micro in (8, 3):
        torch.manual_seed(0)
        policy = ToyPolicy(ToyConfig()).double()
        sft_train(policy, ex, _cfg(micro_batch_size=micro, steps=2), env=DistEnv())
        finals.append(torch.cat([p.detach().reshape(-1) for p in policy.parameters()]))
    assert (finals[0] - finals[1]).abs().max().item() < 1e-9


def test_sft_learns_the_copy_task():
    torch.manual_seed(0)
    policy = ToyPolicy()
    hist = sft_train(policy, copy_examples(), _cfg(steps=40, lr=1e-2, warmup_steps=4), env=DistEnv())
    assert hist[-1]["train/loss"] < 0.5 * hist[0]["train/loss"]
    assert hist[0]["train/lr"] == pytest.approx(1e-2 / 4)  # warmup: first update at lr / warmup_steps


def test_sft_rejects_an_empty_completion_naming_the_example():
    with pytest.raises(ValueError, match="SFT example 9: the completion has no tokens"):
        pad_completions([[1, 2], [3]] + [[]], pad_id=0, device=torch.device("cpu"), indices=[4, 2, 9])


def test_sft_names_the_bad_example_by_its_index_not_its_place_in_the_batch():
    ex = copy_examples()
    ex[5] = (ex[5][0], [])  # batches are shuffled: the error must still say 5
    with pytest.raises(ValueError, match="SFT example 5: the completion has no tokens"):
        sft_train(ToyPolicy(), ex, _cfg(), env=DistEnv())


def _captured_grads(policy):
    """Sum of every gradient each parameter receives (over micro-batches), before the optimizer clears it."""
    got = {n: torch.zeros_like(p) for n, p in policy.named_parameters()}
    for n, p in policy.named_parameters():
        p.register_hook(lambda g, n=n: got[n].add_(g))
    return got


def test_sft_token_weights_scale_each_token_and_keep_the_unweighted_loss():
    ex = copy_examples()
    g = torch.Generator().manual_seed(1)
    weighted = [(p, c, (torch.rand(len(c), generator=g) * 3).tolist()) for p, c in ex]
    torch.manual_seed(0)
    policy = ToyPolicy(ToyConfig()).double()
    ref = ToyPolicy(ToyConfig()).double()
    ref.load_state_dict(policy.state_dict())
    # slow reference: weighted NLL over full-sequence logits, divided by the token count (not the weight sum)
    n_tok = sum(len(c) for _, c in ex)
    loss = 0.0
    for prompt, comp, w in weighted:
        logits = ref.head(ref.hidden(torch.tensor([prompt + comp])))[0, len(prompt) - 1 : -1]
        nll = F.cross_entropy(logits, torch.tensor(comp), reduction="none")
        loss = loss + (nll * torch.tensor(w, dtype=torch.float64)).sum() / n_tok
    loss.backward()
    with torch.no_grad():
        plain = _reference_ce(ref, ex)
    got = _captured_grads(policy)
    hist = sft_train(policy, weighted, _cfg(micro_batch_size=3), env=DistEnv())
    for n, p in ref.named_parameters():
        assert torch.allclose(got[n], p.grad, rtol=1e-9, atol=1e-12), n
    assert max(p.grad.abs().max().item() for p in ref.parameters()) > 1e-3  # the comparison is not of zeros
    assert hist[0]["train/loss"] == pytest.approx(plain, rel=1e-9)  # the log shows the unweighted NLL


def test_sft_token_weights_must_match_the_completion_naming_the_example():
    ex = [(p, c, [1.0] * len(c)) for p, c in copy_examples()]
    ex[5] = (ex[5][0], ex[5][1], [1.0] * (len(ex[5][1]) + 1))
    with pytest.raises(ValueError, match="SFT example 5: .* loss weights for .* completion tokens"):
        sft_train(ToyPolicy(), ex, _cfg(), env=DistEnv())
