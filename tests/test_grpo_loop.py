"""The GRPO loop on the toy policy: it learns, zero-variance groups are counted and optionally dropped,
truncated completions can be masked, the reference syncs on schedule, metrics are flat `group/name` keys,
and configs fail loudly."""

import copy
import json

import pytest
import torch

from grpo_core.config import GRPOConfig, from_dict
from grpo_core.dist import DistEnv, rank_seed, shard_range
from grpo_core.grpo import grpo_train
from grpo_core.toy import ToyPolicy

PROMPTS = [[1, i, 30 - i] for i in range(3, 11)]


def _cfg(**kw):
    base = dict(steps=2, prompts_per_step=4, group_size=4, max_new_tokens=6, lr=1e-2, progress=False, device="cpu",
                micro_batch_size=16)
    base.update(kw)
    return GRPOConfig(**base)


def even_share(prompts, comp, g):
    m = comp.mask.float()
    r = ((comp.ids % 2 == 0).float() * m).sum(1) / m.sum(1).clamp(min=1)
    return r, {"even": r}


def test_grpo_increases_reward_on_toy_task(tmp_path):
    torch.manual_seed(0)
    hist = grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(steps=8, lr=2e-2, beta=0.0, mu=2, out_dir=str(tmp_path)),
                      env=DistEnv())
    first = sum(m["reward/total_mean"] for m in hist[:3]) / 3
    last = sum(m["reward/total_mean"] for m in hist[-3:]) / 3
    assert last > first + 0.15, (first, last)
    rows = [json.loads(ln) for ln in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 8
    for key in rows[0]:
        assert key == "step" or key.count("/") == 1, key
    assert json.loads((tmp_path / "config.json").read_text())["loss_type"] == "grpo"


def _half_constant(prompts, comp, g):
    """Groups of prompts with an odd 2nd token all get reward 1: zero variance."""
    r, _ = even_share(prompts, comp, g)
    const = torch.tensor([p[1] % 2 == 1 for p in prompts]).repeat_interleave(g)
    r = torch.where(const, torch.ones_like(r), r)
    return r, {"even": r}


@pytest.mark.parametrize("drop", [False, True])
def test_zero_variance_groups_are_counted_and_optionally_dropped(drop):
    torch.manual_seed(0)
    hist = grpo_train(ToyPolicy(), PROMPTS, _half_constant, _cfg(steps=1, drop_zero_std_groups=drop), env=DistEnv())
    m = hist[0]
    assert m["reward/zero_std_frac"] >= 0.5  # 2 of the 4 prompts are constant by construction
    n_rows = 16 - 4 * round(m["reward/zero_std_frac"] * 4) if drop else 16
    assert m["train/seqs"] == n_rows


def test_mask_truncated_removes_loss_from_length_stopped_rows():
    torch.manual_seed(0)
    # no stop token: every completion runs out of budget, so masking leaves no token and no gradient
    hist = grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(steps=1, mask_truncated=True, beta=0.0), env=DistEnv())
    assert hist[0]["completion/truncated_frac"] == 1.0
    assert hist[0]["train/loss"] == 0.0 and hist[0]["train/grad_norm"] == 0.0
    torch.manual_seed(0)
    hist = grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(steps=1, mask_truncated=False, beta=0.0), env=DistEnv())
    assert hist[0]["train/grad_norm"] > 0.0


@pytest.mark.parametrize("sync_every", [0, 2])
def test_reference_model_syncs_every_k_steps(sync_every):
    torch.manual_seed(0)
    policy = ToyPolicy()
    ref = copy.deepcopy(policy)
    start = copy.deepcopy(policy.state_dict())
    hist = grpo_train(policy, PROMPTS, even_share, _cfg(steps=2, ref_sync_every=sync_every), env=DistEnv(),
                      ref_policy=ref)
    synced = all(torch.equal(ref.state_dict()[k], policy.state_dict()[k]) for k in start)
    unchanged = all(torch.equal(ref.state_dict()[k], start[k]) for k in start)
    assert (synced, unchanged) == ((True, False) if sync_every else (False, True))
    assert hist[1]["train/kl"] > 0.0  # by step 2 the policy has moved away from the step-1 reference


def test_config_errors_name_the_key():
    with pytest.raises(ValueError, match=r"grpo.toml \[grpo\]: unknown key\(s\) \['betaa'\]"):
        from_dict(GRPOConfig, {"betaa": 0.1}, where="grpo.toml [grpo]")
    with pytest.raises(ValueError, match="loss_type"):
        from_dict(GRPOConfig, {"loss_type": "bnpo"})
    with pytest.raises(ValueError, match="group_size"):
        from_dict(GRPOConfig, {"group_size": 1})
    cfg = from_dict(GRPOConfig, {"adam_betas": [0.9, 0.95], "stop_token_ids": [2]})
    assert cfg.adam_betas == (0.9, 0.95) and cfg.stop_token_ids == (2,) and cfg.eps_high == 0.2
    with pytest.raises(ValueError, match="'grammar_temperature' must be > 0"):
        from_dict(GRPOConfig, {"grammar_temperature": 0.0})
    with pytest.raises(ValueError, match="'grammar_temperature' is the temperature inside a grammar's block"):
        grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(grammar_temperature=0.5), env=DistEnv())


def test_rank_seeds_differ_and_shards_hold_whole_prompts():
    seeds = {rank_seed(0, step, rank) for step in range(3) for rank in range(4)}
    assert len(seeds) == 12
    assert [shard_range(8, DistEnv(rank=r, world_size=4)) for r in range(4)] == [(0, 2), (2, 4), (4, 6), (6, 8)]
    with pytest.raises(ValueError, match="divisible by the world size"):
        shard_range(6, DistEnv(rank=0, world_size=4))


def _two_modes(strata: bool):
    """Reward 2 for a first token below 16 (the 'mode', a choice between strata) plus the even share of the rest
    (a choice within either mode). With strata the between-mode bonus is invisible to the advantages."""
    def fn(prompts, comp, g):
        m = comp.mask.float()[:, 1:]
        low = comp.ids[:, 0] < 16
        even = ((comp.ids[:, 1:] % 2 == 0).float() * m).sum(1) / m.sum(1).clamp(min=1)
        r = 2.0 * low.float() + even
        return (r, {"low": low.float(), "even": even}) + ((low.long(),) if strata else ())
    return fn


def test_strata_keep_grpo_from_trading_between_them_but_not_from_learning_within():
    def final(strata):
        lows, evens = [], []
        for seed in range(3):
            torch.manual_seed(seed)
            h = grpo_train(ToyPolicy(), PROMPTS, _two_modes(strata), _cfg(steps=12, lr=2e-2, beta=0.0, mu=2),
                           env=DistEnv())
            lows.append(sum(m["reward/low_mean"] for m in h[-3:]) / 3)
            evens.append(sum(m["reward/even_mean"] for m in h[-3:]) / 3)
            assert ("reward/strata_mixed_frac" in h[-1]) == strata
        return sum(lows) / 3, sum(evens) / 3

    plain_low, plain_even = final(False)
    strat_low, strat_even = final(True)
    assert plain_low > 0.8  # plain GRPO moves to the rewarded mode
    assert strat_low < plain_low - 0.3  # with strata it does not
    assert plain_even > 0.85 and strat_even > 0.85  # both still learn the choice inside a mode


def test_reward_fn_with_strata_of_the_wrong_shape_is_a_clear_error():
    def bad(prompts, comp, g):
        r = torch.zeros(comp.ids.shape[0])
        return r, {}, torch.zeros(3, dtype=torch.long)
    with pytest.raises(ValueError, match="strata of shape"):
        grpo_train(ToyPolicy(), PROMPTS, bad, _cfg(steps=1), env=DistEnv())


def test_kl_weight_fn_holds_its_tokens_to_the_reference_and_a_wrong_shape_is_a_clear_error():
    # Weighing up the KL on every token keeps the policy nearer the reference than the plain step does.
    def kl_after(fn):
        torch.manual_seed(0)
        h = grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(steps=4, lr=2e-2, beta=0.1), env=DistEnv(),
                       kl_weight_fn=fn)
        return h[-1]["train/kl"]
    plain = kl_after(None)
    held = kl_after(lambda ids, mask, states: torch.full(ids.shape, 50.0))
    assert held < 0.5 * plain, (held, plain)
    with pytest.raises(ValueError, match="kl_weight_fn returned shape"):
        grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(steps=1), env=DistEnv(),
                   kl_weight_fn=lambda ids, mask, states: torch.ones(ids.shape[0]))


def test_strata_metrics_count_lone_rows_and_mixed_groups():
    # strata [0, 0, 1, 2] in every group of 4: rows 3 and 4 are alone (half the rows), every group is mixed
    def fn(prompts, comp, g):
        r, _ = even_share(prompts, comp, g)
        return r, {"even": r}, torch.tensor([0, 0, 1, 2]).repeat(comp.ids.shape[0] // 4)
    m = grpo_train(ToyPolicy(), PROMPTS, fn, _cfg(steps=1), env=DistEnv())[0]
    assert m["reward/strata_alone_frac"] == 0.5
    assert m["reward/strata_mixed_frac"] == 1.0


def test_token_advantages_take_the_block_advantage_inside_the_grammar():
    from grpo_core.rollout import token_advantages
    states = torch.tensor([[0, 0, 1, 2, 0], [0, 3, 3, 0, 0]])
    got = token_advantages(torch.tensor([1.0, -1.0]), torch.tensor([0.5, 2.0]), states)
    assert got.tolist() == [[1.0, 1.0, 0.5, 0.5, 1.0], [-1.0, 2.0, 2.0, -1.0, -1.0]]


OPEN = 7  # the toy grammar's block opens at this token and runs to the end of the completion


def _open_grammar(v):
    """Every token allowed in both states; OPEN moves free text (0) into the block (1), which it never leaves."""
    from vlm.grammar import TokenGrammar
    step = torch.zeros(2, v, dtype=torch.int16)
    step[0, OPEN] = 1
    step[1] = 1
    return TokenGrammar(torch.ones(2, v, dtype=torch.bool), step)


def test_block_strata_give_the_block_tokens_their_strata_advantage():
    """The rollout's per-token advantages against a slow, straightforward version: before the first OPEN, the
    group's (r - mean) / (std + eps); from the token after it on, the same with the mean over the row's block
    stratum (here the parity of the row's first token), and 0 for a row alone in its stratum."""
    from grpo_core.metrics import Sums
    from grpo_core.rollout import BlockCredit, rollout

    policy = ToyPolicy()
    cfg = _cfg(max_new_tokens=8, group_size=4)
    first = {}

    def fn(prompts, comp, g):
        r, _ = even_share(prompts, comp, g)
        first["ids"], first["r"] = comp.ids.clone(), r.double()
        return r, {"even": r}, None, BlockCredit(strata=comp.ids[:, 0] % 2)

    torch.manual_seed(0)
    grammar = _open_grammar(policy.cfg.vocab_size)
    b = rollout(DistEnv(), policy, policy.prepare(PROMPTS[:4]), PROMPTS[:4], fn, cfg, 0, Sums(), grammar)
    ids, r = first["ids"], first["r"]
    assert b.advantages.shape == ids.shape
    expect = torch.zeros(ids.shape, dtype=torch.float64)
    n_block = 0
    for i in range(ids.shape[0]):
        grp = range(i // 4 * 4, i // 4 * 4 + 4)
        std = torch.stack([r[j] for j in grp]).std().item()
        group_adv = (r[i] - sum(r[j] for j in grp) / 4) / (std + 1e-4)
        same = [j for j in grp if ids[j, 0] % 2 == ids[i, 0] % 2]
        block_adv = 0.0 if len(same) == 1 else (r[i] - sum(r[j] for j in same) / len(same)) / (std + 1e-4)
        if std == 0:
            group_adv = block_adv = 0.0
        opened = False
        for t in range(ids.shape[1]):
            expect[i, t] = block_adv if opened else group_adv
            n_block += opened
            opened = opened or ids[i, t].item() == OPEN
    assert n_block > 0  # the draw holds block tokens, so the test can tell the two advantages apart
    assert torch.allclose(b.advantages.double(), expect, atol=1e-5)


def test_block_rewards_judge_the_block_tokens_and_strata_alone_judge_by_the_total():
    """BlockCredit(rewards=...): the block's tokens take the group advantage of those rewards, the tokens before it
    the total's; against the formula written out."""
    from grpo_core.metrics import Sums
    from grpo_core.rollout import BlockCredit, rollout

    policy = ToyPolicy()
    seen = {}

    def fn(prompts, comp, g):
        r, _ = even_share(prompts, comp, g)
        low = (comp.ids < 16).float().mean(1)  # another reward for the block
        seen.update(ids=comp.ids.clone(), r=r.double(), low=low.double())
        return r, {"even": r}, None, BlockCredit(rewards=low)

    torch.manual_seed(1)
    b = rollout(DistEnv(), policy, policy.prepare(PROMPTS[:4]), PROMPTS[:4], fn, _cfg(max_new_tokens=8), 0, Sums(),
                _open_grammar(policy.cfg.vocab_size))

    def adv(x):  # [B] -> [B], group of 4, as written in losses.group_advantages' docstring
        x = x.view(-1, 4)
        a = (x - x.mean(1, keepdim=True)) / (x.std(1, keepdim=True) + 1e-4)
        return torch.where((x.amax(1) == x.amin(1))[:, None], torch.zeros_like(a), a).reshape(-1)
    ids = seen["ids"]
    opened = (torch.cumsum((ids == OPEN).long(), 1) - (ids == OPEN).long()) > 0  # after the first OPEN
    assert opened.any() and (~opened).any()
    expect = torch.where(opened, adv(seen["low"])[:, None], adv(seen["r"])[:, None])
    assert torch.allclose(b.advantages.double(), expect, atol=1e-5)


def test_median_baseline_reaches_the_rollouts_advantages():
    """cfg.baseline = "median": each row's advantage is (r - the group's median) / (its std + eps), here against
    the rewards the reward function saw, with the median taken by sorting."""
    from grpo_core.metrics import Sums
    from grpo_core.rollout import rollout

    policy = ToyPolicy()
    seen = {}

    def fn(prompts, comp, g):
        r, _ = even_share(prompts, comp, g)
        seen["r"] = r.double()
        return r, {"even": r}

    torch.manual_seed(2)
    b = rollout(DistEnv(), policy, policy.prepare(PROMPTS[:4]), PROMPTS[:4], fn,
                _cfg(max_new_tokens=8, baseline="median"), 0, Sums())
    expect = []
    for grp in seen["r"].view(-1, 4).tolist():
        lo, hi = sorted(grp)[1:3]
        std = torch.tensor(grp).std().item()
        expect += [0.0 if std == 0 else (x - (lo + hi) / 2) / (std + 1e-4) for x in grp]
    mean_baseline = [x - sum(grp) / 4 for grp in seen["r"].view(-1, 4).tolist() for x in grp]
    assert any(abs(e) > 1e-3 for e in expect) and expect != pytest.approx(mean_baseline, abs=1e-3)
    assert b.advantages.double().tolist() == pytest.approx(expect, abs=1e-5)
    with pytest.raises(ValueError, match="config key 'baseline' must be one of"):
        from_dict(GRPOConfig, {"baseline": "mode"})


def test_batch_scaled_block_rewards_use_the_global_batchs_std(monkeypatch):
    """scale_rewards = "batch": the block rewards are divided by their std over every rank's rows. A second rank is
    stood in for by reduce_sums, which adds its sums (4 rows worth of rewards 0 and 1)."""
    import grpo_core.rollout as ro
    from grpo_core.metrics import Sums
    from grpo_core.rollout import BlockCredit, rollout

    other = [0.0, 1.0, 0.0, 1.0]

    def two_ranks(env, sums):
        return {"n": sums["n"] + len(other), "s": sums["s"] + sum(other), "sq": sums["sq"] + sum(x * x for x in other)}
    monkeypatch.setattr(ro, "reduce_sums", two_ranks)
    policy = ToyPolicy()
    seen = {}

    def fn(prompts, comp, g):
        r, _ = even_share(prompts, comp, g)
        low = (comp.ids < 16).float().mean(1)
        seen.update(ids=comp.ids.clone(), low=low.double())
        return r, {"even": r}, None, BlockCredit(rewards=low)

    torch.manual_seed(1)
    b = rollout(DistEnv(), policy, policy.prepare(PROMPTS[:4]), PROMPTS[:4], fn,
                _cfg(max_new_tokens=8, scale_rewards="batch"), 0, Sums(), _open_grammar(policy.cfg.vocab_size))
    low = seen["low"]
    std = torch.cat([low, torch.tensor(other, dtype=torch.float64)]).std().item()
    assert abs(std - low.std().item()) > 1e-3  # the two ranks' std is not this rank's alone
    g = low.view(-1, 4)
    block = ((g - g.mean(1, keepdim=True)) / (std + 1e-4))
    block = torch.where((g.amax(1) == g.amin(1))[:, None], torch.zeros_like(block), block).reshape(-1)
    ids = seen["ids"]
    opened = (torch.cumsum((ids == OPEN).long(), 1) - (ids == OPEN).long()) > 0
    assert opened.any()
    assert torch.allclose(b.advantages.double()[opened], block[:, None].expand_as(ids)[opened], atol=1e-5)


def test_block_credit_without_a_grammar_or_of_the_wrong_shape_are_clear_errors():
    from grpo_core.rollout import BlockCredit

    def fn(block):
        def f(prompts, comp, g):
            r, _ = even_share(prompts, comp, g)
            return r, {"even": r}, None, block(comp.ids.shape[0])
        return f
    grammar = _open_grammar(ToyPolicy().cfg.vocab_size)
    with pytest.raises(ValueError, match="BlockCredit, which needs a grammar"):
        grpo_train(ToyPolicy(), PROMPTS, fn(lambda n: BlockCredit(strata=torch.zeros(n))), _cfg(steps=1), env=DistEnv())
    with pytest.raises(ValueError, match="block strata of shape"):
        grpo_train(ToyPolicy(), PROMPTS, fn(lambda n: BlockCredit(strata=torch.zeros(3))), _cfg(steps=1),
                   env=DistEnv(), grammar=grammar)
    with pytest.raises(ValueError, match="block rewards of shape"):
        grpo_train(ToyPolicy(), PROMPTS, fn(lambda n: BlockCredit(rewards=torch.zeros(n + 1))), _cfg(steps=1),
                   env=DistEnv(), grammar=grammar)
    with pytest.raises(ValueError, match="must be a BlockCredit"):
        grpo_train(ToyPolicy(), PROMPTS, fn(lambda n: torch.zeros(n)), _cfg(steps=1), env=DistEnv(), grammar=grammar)


def test_held_out_check_runs_at_start_every_k_steps_and_at_the_end(tmp_path):
    """`eval_every` + eval_fn: records at steps 0, K, 2K, ... and the last, each from the policy as it was then, in
    eval mode without grad; here the held-out greedy reward rises as the policy learns the toy task."""
    from vlm.sampler import SamplingParams

    held_out = [[1, i, 30 - i] for i in range(11, 15)]  # prompts the loop never trains on
    seen = []

    def eval_fn(policy):
        seen.append((policy.training, torch.is_grad_enabled()))
        comp = policy.generate(policy.prepare(held_out), 1, SamplingParams(max_new_tokens=6, greedy=True))
        r, _ = even_share(held_out, comp, 1)
        return {"eval/even": r.mean()}

    torch.manual_seed(0)
    cfg = _cfg(steps=8, lr=2e-2, beta=0.0, mu=2, out_dir=str(tmp_path), eval_every=3)
    checked = ToyPolicy()
    hist = grpo_train(checked, PROMPTS, even_share, cfg, env=DistEnv(), eval_fn=eval_fn)
    torch.manual_seed(0)
    plain = ToyPolicy()
    grpo_train(plain, PROMPTS, even_share, _cfg(steps=8, lr=2e-2, beta=0.0, mu=2), env=DistEnv())
    for a, b in zip(checked.parameters(), plain.parameters()):  # the check changes nothing the run learns
        assert torch.equal(a, b)
    rows = [json.loads(ln) for ln in (tmp_path / "eval.jsonl").read_text().splitlines()]
    assert [r["step"] for r in rows] == [0, 3, 6, 8]
    assert all(set(r) == {"step", "eval/even", "perf/eval_s"} for r in rows)
    assert seen == [(False, False)] * 4
    assert rows[-1]["eval/even"] > rows[0]["eval/even"] + 0.15, rows
    assert len(hist) == 8 and not any(k.startswith("eval/") for m in hist for k in m)  # training records stay apart
    # off without an eval_fn, or with eval_every = 0
    grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(out_dir=str(tmp_path / "b"), eval_every=1), env=DistEnv())
    grpo_train(ToyPolicy(), PROMPTS, even_share, _cfg(out_dir=str(tmp_path / "c")), env=DistEnv(), eval_fn=eval_fn)
    assert not (tmp_path / "b" / "eval.jsonl").exists() and not (tmp_path / "c" / "eval.jsonl").exists()
    assert len(seen) == 4
    with pytest.raises(ValueError, match="eval_every"):
        from_dict(GRPOConfig, {"eval_every": -1})


def test_held_out_records_survive_a_resume_once_each(tmp_path):
    """A run resumed from its step-4 checkpoint keeps the checks of steps 0, 2, 4 and adds 6; a run started again
    from step 0 in the same directory (resume = false) starts the file afresh instead of repeating step 0."""
    calls = []

    def eval_fn(policy):
        calls.append(1)
        return {"eval/w": policy.head.weight.sum()}

    def run(steps, out, save_every, resume=True):
        torch.manual_seed(0)
        cfg = _cfg(steps=steps, out_dir=str(out), eval_every=2, save_every=save_every, resume=resume)
        grpo_train(ToyPolicy(), PROMPTS, even_share, cfg, env=DistEnv(), eval_fn=eval_fn)
        return [json.loads(ln) for ln in (out / "eval.jsonl").read_text().splitlines()]

    first = run(4, tmp_path / "a", 2)
    resumed = run(6, tmp_path / "a", 2)
    assert [r["step"] for r in first] == [0, 2, 4] and [r["step"] for r in resumed] == [0, 2, 4, 6]
    assert resumed[:3] == first and len(calls) == 4  # the resumed run checked only step 6
    again = run(2, tmp_path / "b", 0)
    assert [r["step"] for r in run(2, tmp_path / "b", 0, resume=False)] == [r["step"] for r in again] == [0, 2]
