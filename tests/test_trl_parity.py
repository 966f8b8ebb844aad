"""Our GRPO update against TRL's, on the same weights and the same rollout batch.

TRL's `GRPOTrainer._compute_loss` (the peer engine, run as released) and `grpo_core.grpo.grpo_update` are given one
batch: two prompts of different lengths (so TRL left-pads them), three completions each of different lengths,
advantages from `group_advantages`, old log-probs off the current policy (so the ratio is not 1 and both clip
bounds bite) and reference log-probs from a perturbed copy. The loss and every parameter's gradient must agree for
each of TRL's loss normalisations that grpo_core has (grpo, dapo, dr_grpo). trl is a test-only dependency here,
as transformers is: the product never imports it.
"""

from __future__ import annotations

import copy

import pytest
import torch

from bench.generate import hf_from_ours
from bench.trl_race import word_tokenizer
from grpo_core.config import GRPOConfig
from grpo_core.grpo import grpo_update
from grpo_core.losses import group_advantages, loss_denominator
from grpo_core.metrics import Sums
from grpo_core.rollout import RolloutBatch, policy_logprobs
from vlm import VLM, VLMPrompt, preset

G, T_MAX, TEMP, BETA, EPS, EPS_HIGH = 3, 7, 0.9, 0.04, 0.2, 0.28


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from datasets import Dataset
    from trl import GRPOConfig as TRLConfig
    from trl import GRPOTrainer

    torch.manual_seed(0)
    cfg = preset("micro", text_only=True)
    cfg.pad_token_id = 0
    ours = VLM(cfg).init_weights(std=0.1)
    out = tmp_path_factory.mktemp("trl")
    hf_from_ours(ours).save_pretrained(out / "model")
    g = torch.Generator().manual_seed(1)
    prompts = [torch.randint(16, cfg.lm.vocab_size, (n,), generator=g).tolist() for n in (9, 5)]
    lengths = torch.tensor([7, 3, 5, 1, 6, 7])  # per completion, at most T_MAX
    ids = torch.randint(16, cfg.lm.vocab_size, (len(lengths), T_MAX), generator=g)
    mask = torch.arange(T_MAX)[None] < lengths[:, None]  # [B, T] prefix masks
    ids = ids.masked_fill(~mask, 0)
    tok = word_tokenizer(cfg.lm.vocab_size)
    args = TRLConfig(
        output_dir=str(out / "run"), per_device_train_batch_size=len(lengths), num_generations=G,
        max_completion_length=T_MAX, temperature=TEMP, beta=BETA, epsilon=EPS, epsilon_high=EPS_HIGH,
        use_cpu=True, bf16=False, report_to=[], disable_dropout=True, model_init_kwargs={"dtype": torch.float32},
    )  # loss_type and use_bias_correction_kl are set per test case
    trainer = GRPOTrainer(model=str(out / "model"), reward_funcs=lambda **kw: [0.0] * len(kw["prompts"]),
                          args=args, processing_class=tok,
                          train_dataset=Dataset.from_dict({"prompt": ["t16"] * len(lengths)}))

    # one rollout batch: advantages, old log-probs that differ from the current ones, reference log-probs
    rewards = torch.tensor([0.1, 0.9, 0.4, 0.3, 0.3, 1.2])
    adv, _ = group_advantages(rewards, G)
    ctx = ours.prepare([VLMPrompt(p) for p in prompts])
    rows = torch.arange(len(lengths)) // G
    with torch.no_grad():
        logp, _ = policy_logprobs(ours, ctx, rows, ids, mask, TEMP, 1024)
        ref_model = copy.deepcopy(ours)
        for p in ref_model.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=g))
        ref, _ = policy_logprobs(ref_model, ctx, rows, ids, mask, TEMP, 1024)
    old = (logp + 0.3 * torch.randn(logp.shape, generator=g)).masked_fill(~mask, 0.0)
    batch = RolloutBatch(prompt_index=rows, ids=ids, gen_mask=mask, loss_mask=mask, advantages=adv, old_logp=old,
                         ref_logp=ref)

    # the same batch in TRL's layout: prompts left-padded, one row per completion
    p_len = max(len(p) for p in prompts)
    p_ids = torch.zeros(len(prompts), p_len, dtype=torch.long)
    p_mask = torch.zeros(len(prompts), p_len, dtype=torch.long)
    for i, p in enumerate(prompts):
        p_ids[i, p_len - len(p):] = torch.tensor(p)
        p_mask[i, p_len - len(p):] = 1
    inputs = {
        "prompt_ids": p_ids[rows], "prompt_mask": p_mask[rows], "completion_ids": ids,
        "completion_mask": mask.long(), "advantages": adv, "old_per_token_logps": old, "ref_per_token_logps": ref,
        "num_items_in_batch": mask.sum(),
    }
    return ours, prompts, batch, trainer, inputs


def our_grads(ours, prompts, batch, loss_type, kl_ratio_correction):
    cfg = GRPOConfig(mu=2, beta=BETA, epsilon=EPS, epsilon_high=EPS_HIGH, temperature=TEMP, loss_type=loss_type,
                     max_new_tokens=T_MAX, group_size=G, micro_batch_size=G,  # two micro-batches of one group
                     kl_ratio_correction=kl_ratio_correction)
    model = copy.deepcopy(ours).train()
    ctx = model.prepare([VLMPrompt(p) for p in prompts])
    denom = loss_denominator(loss_type, batch.ids.shape[0], int(batch.loss_mask.sum()), T_MAX)
    sums = Sums()
    grpo_update(model, ctx, batch, cfg, denom, sums)
    grads = {n.removeprefix("language_model."): p.grad for n, p in model.named_parameters() if p.grad is not None}
    return sums.s["train/loss"], grads


@pytest.mark.parametrize("kl_ratio_correction", [False, True], ids=["k3", "k3-times-ratio"])
@pytest.mark.parametrize("loss_type", ["grpo", "dapo", "dr_grpo"])
def test_our_update_is_trls_on_the_same_batch(setup, loss_type, kl_ratio_correction):
    ours, prompts, batch, trainer, inputs = setup
    trainer.loss_type = loss_type
    trainer.args.use_bias_correction_kl = kl_ratio_correction
    trainer.current_gradient_accumulation_steps = 1  # set by Trainer's loop, which this test does not run
    model = trainer.model
    model.train()
    model.zero_grad(set_to_none=True)
    trl_loss = trainer._compute_loss(model, inputs)
    trl_loss.backward()
    trl_grads = {n: p.grad for n, p in model.named_parameters()}
    loss, grads = our_grads(ours, prompts, batch, loss_type, kl_ratio_correction)

    assert loss == pytest.approx(trl_loss.item(), rel=1e-5, abs=1e-8)
    assert set(grads) == set(trl_grads)
    for name, g in grads.items():
        ref = trl_grads[name]
        assert ref.abs().max() > 0, name  # every weight takes part
        err = (g - ref).abs().max().item()
        assert err <= 1e-5 * ref.abs().max().item() + 1e-7, f"{name}: max |ours - TRL| {err:.2e}"
    # the batch exercises both clip bounds and the KL term (else a sign error in one would go unseen)
    with torch.no_grad():
        logp = trainer._get_per_token_logps_and_entropies(
            model, torch.cat([inputs["prompt_ids"], ids := inputs["completion_ids"]], 1),
            torch.cat([inputs["prompt_mask"], inputs["completion_mask"]], 1), ids.shape[1])[0]
    m = batch.loss_mask
    ratio = torch.exp(logp - batch.old_logp)[m]
    assert bool((ratio > 1 + EPS_HIGH).any()) and bool((ratio < 1 - EPS).any())
    assert (batch.ref_logp - logp)[m].abs().min() > 0
