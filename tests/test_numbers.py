"""The number-token loss: values read by place, E_p|v - v*| by hand, and its gradient in SFT against a slow
reference over full-sequence logits."""

import pytest
import torch
import torch.nn.functional as F

from grpo_core.config import SFTConfig
from grpo_core.dist import DistEnv
from grpo_core.numbers import NumberTokens, number_token_loss
from grpo_core.sft import sft_train
from grpo_core.toy import ToyConfig, ToyPolicy

# a hand vocabulary in the micro BPE's style: "12.41" is "12", ".", "41"
VOCAB = ["<pad>", "[(", "12", ".", "41", ",", " 0", "00", "4", ")]", " -", "x7", "<|im_end|>", " ."]


def _numbers(vocab=VOCAB):
    return NumberTokens.from_vocab(lambda i: vocab[i], len(vocab))


def test_number_tokens_are_read_as_integers_and_as_fractions():
    nt = _numbers()
    assert nt.ids.tolist() == [2, 4, 6, 7, 8]  # "12", "41", " 0", "00", "4"; not "x7"
    assert nt.values[0].tolist() == [12.0, 41.0, 0.0, 0.0, 4.0]
    assert nt.values[1].tolist() == pytest.approx([0.12, 0.41, 0.0, 0.0, 0.4])
    assert nt.point_ids.tolist() == [3, 13]


def test_targets_mark_each_number_with_its_place():
    nt = _numbers()
    # "[(12.41, 0.00)]" then a number at column 0 of the second row, and a padded tail
    ids = torch.tensor([[1, 2, 3, 4, 5, 6, 3, 7, 9], [8, 13, 8, 0, 0, 0, 0, 0, 0]])
    mask = torch.tensor([[True] * 9, [True] * 3 + [False] * 6])
    where, kind, col = nt.targets(ids, mask)
    assert where.nonzero().tolist() == [[0, 1], [0, 3], [0, 5], [0, 7], [1, 0], [1, 2]]
    assert kind.tolist() == [0, 1, 0, 1, 0, 1]  # "4" after " ." is a fraction; "4" opening a row is not
    assert nt.ids[col].tolist() == [2, 4, 6, 7, 8, 8]


def test_targets_can_start_at_a_token():
    nt = NumberTokens.from_vocab(lambda i: VOCAB[i], len(VOCAB), start_id=1)
    # "12 . 41 [( 12 . 41": only the numbers after "[(" count; a row without it has none
    ids = torch.tensor([[2, 3, 4, 1, 2, 3, 4], [2, 3, 4, 5, 2, 3, 4]])
    where, kind, _ = nt.targets(ids, torch.ones_like(ids, dtype=torch.bool))
    assert where.nonzero().tolist() == [[0, 4], [0, 6]] and kind.tolist() == [0, 1]


def test_number_token_loss_is_the_expected_distance_by_hand():
    nt = _numbers()
    weight = torch.eye(5, 5).repeat(3, 1)[: len(VOCAB)]  # [V, H]: token i's logit is hidden[i % 5]
    hidden = torch.tensor([[0.0, 1.0, 2.0, 0.5, -1.0], [3.0, 0.0, 0.0, 1.0, 0.0]])  # [2, H]
    kind, col = torch.tensor([0, 1]), torch.tensor([0, 1])  # integer "12", then fraction "41"
    got = number_token_loss(hidden, weight, nt, kind, col)
    # slow: the logits of number tokens 2, 4, 6, 7, 8 are hidden[2 % 5], hidden[4], hidden[1], hidden[2], hidden[3]
    expected = []
    for h, k, target in ((hidden[0], 0, 12.0), (hidden[1], 1, 0.41)):
        z = torch.stack([h[2], h[4], h[1], h[2], h[3]])
        p = torch.softmax(z, 0)
        vals = [12.0, 41.0, 0.0, 0.0, 4.0] if k == 0 else [0.12, 0.41, 0.0, 0.0, 0.4]
        expected.append(sum(pi * abs(v - target) for pi, v in zip(p.tolist(), vals)))
    assert got.tolist() == pytest.approx(expected, rel=1e-6)


def test_number_token_loss_ranks_near_mistakes_below_far_ones():
    nt = _numbers()
    weight = torch.eye(len(VOCAB))
    near, far, right = (torch.zeros(1, len(VOCAB)) for _ in range(3))
    near[0, 8] = 20.0  # all mass on "4" (0.4) for a target of 0.41
    far[0, 6] = 20.0  # all mass on " 0" (0.0)
    right[0, 4] = 20.0
    loss = [number_token_loss(h, weight, nt, torch.tensor([1]), torch.tensor([1])).item() for h in (near, far, right)]
    assert loss[0] == pytest.approx(0.01, abs=1e-6) and loss[1] == pytest.approx(0.41, abs=1e-6)
    assert loss[2] == pytest.approx(0.0, abs=1e-6)


def test_from_vocab_without_numbers_is_an_error():
    with pytest.raises(ValueError, match="no number tokens"):
        NumberTokens.from_vocab(lambda i: "ab"[i], 2)


def _toy_vocab(i):
    # token ids 3..12 are "0".."9", 13 is ".", the rest are words
    return str(i - 3) if 3 <= i <= 12 else ("." if i == 13 else f"w{i}")


def test_sft_number_loss_gradient_matches_a_slow_reference():
    g = torch.Generator().manual_seed(0)
    ex = []
    for i in range(6):  # completions like "7 . 3 w20": a number, a point, a fraction digit, a word
        d = torch.randint(3, 13, (3,), generator=g).tolist()
        ex.append(([1, 20 + i], [d[0], 13, d[1], 20 + i, 2][: 3 + i % 3]))
    nt = NumberTokens.from_vocab(_toy_vocab, 32)
    torch.manual_seed(0)
    policy = ToyPolicy(ToyConfig()).double()
    ref = ToyPolicy(ToyConfig()).double()
    ref.load_state_dict(policy.state_dict())
    lam, n_tok = 0.7, sum(len(c) for _, c in ex)
    loss, ntl_sum, ntl_n = 0.0, 0.0, 0
    w_num = ref.head.weight[3:13]  # [10, D]: the digit tokens, in value order
    for prompt, comp in ex:
        logits = ref.head(ref.hidden(torch.tensor([prompt + comp])))[0, len(prompt) - 1 : -1]  # [Tc, V]
        h = ref.hidden(torch.tensor([prompt + comp]))[0, len(prompt) - 1 : -1]  # [Tc, D]
        loss = loss + F.cross_entropy(logits, torch.tensor(comp), reduction="sum") / n_tok
        for j, t in enumerate(comp):
            if not 3 <= t <= 12:
                continue
            frac = j > 0 and comp[j - 1] == 13
            vals = torch.arange(10, dtype=torch.float64) / (10.0 if frac else 1.0)
            p = torch.softmax(h[j] @ w_num.t(), 0)
            e = (p * (vals - vals[t - 3]).abs()).sum()
            loss = loss + lam * e / n_tok
            ntl_sum, ntl_n = ntl_sum + e.item(), ntl_n + 1
    loss.backward()
    got = {n: torch.zeros_like(p) for n, p in policy.named_parameters()}
    for n, p in policy.named_parameters():
        p.register_hook(lambda gr, n=n: got[n].add_(gr))
    cfg = SFTConfig(steps=1, batch_size=6, micro_batch_size=4, lr=1e-3, progress=False, device="cpu",
                    max_grad_norm=0.0, number_loss=lam)
    hist = sft_train(policy, ex, cfg, env=DistEnv(), numbers=nt)
    for n, p in ref.named_parameters():
        assert torch.allclose(got[n], p.grad, rtol=1e-9, atol=1e-12), n
    assert hist[0]["train/number_loss"] == pytest.approx(ntl_sum / ntl_n, rel=1e-9)
    # without the term the gradient differs: the comparison above can fail
    policy2 = ToyPolicy(ToyConfig()).double()
    policy2.load_state_dict(ref.state_dict())
    got2 = {n: torch.zeros_like(p) for n, p in policy2.named_parameters()}
    for n, p in policy2.named_parameters():
        p.register_hook(lambda gr, n=n: got2[n].add_(gr))
    sft_train(policy2, ex, SFTConfig(**{**cfg.__dict__, "number_loss": 0.0}), env=DistEnv())
    assert any(not torch.allclose(got2[n], p.grad, rtol=1e-6) for n, p in ref.named_parameters())


def test_sft_number_loss_needs_the_number_tokens():
    cfg = SFTConfig(steps=1, batch_size=2, micro_batch_size=2, progress=False, device="cpu", number_loss=1.0)
    with pytest.raises(ValueError, match="number_loss > 0 needs"):
        sft_train(ToyPolicy(), [([1, 2], [3, 4])] * 2, cfg, env=DistEnv())
    with pytest.raises(ValueError, match="number_loss"):
        SFTConfig(number_loss=-1.0).validate()
