"""GRPO on the `micro` VLM (images, prefix-shared sampler) and the builders the distributed and resume tests share.

`ReplayPolicy` makes sampling a function of each prompt alone (one generator per prompt, seeded from its ids), so
a run split over ranks and a single-process run over the union of the ranks' prompts see the same completions.
"""

from __future__ import annotations

import torch
from torch import nn

from grpo_core.config import GRPOConfig
from grpo_core.dist import DistEnv
from grpo_core.grpo import grpo_train
from grpo_core.policy import Completions
from vlm import VLM, VLMContext, VLMPrompt, preset

IMG_ID, PAD_ID, STOP_ID = 500, 0, 7


def build_micro(seed: int = 0) -> VLM:
    cfg = preset("micro")
    cfg.img_context_token_id, cfg.pad_token_id = IMG_ID, PAD_ID
    torch.manual_seed(seed)
    return VLM(cfg).init_weights(std=0.1)


def make_prompts(n: int, seed: int = 0, dtype: torch.dtype = torch.float32) -> list[VLMPrompt]:
    """Prompts of different lengths; every second one has an image."""
    g = torch.Generator().manual_seed(seed)
    out = []
    for i in range(n):
        text = torch.randint(10, 400, (3 + i % 4,), generator=g).tolist()
        if i % 2 == 0:
            out.append(VLMPrompt([1, *[IMG_ID] * 4, *text], torch.randn(1, 3, 56, 56, generator=g).to(dtype)))
        else:
            out.append(VLMPrompt([1, *text]))
    return out


class ReplayPolicy(nn.Module):
    """The VLM with per-prompt sampling seeds; everything else is the VLM's own method."""

    def __init__(self, vlm: VLM) -> None:
        super().__init__()
        self.vlm = vlm
        self.prepare_calls = 0

    def prepare(self, prompts):
        self.prepare_calls += 1
        return self.vlm.prepare(prompts)

    def generate(self, ctx: VLMContext, group_size, params, generator=None) -> Completions:
        outs = []
        for p in range(len(ctx.input_ids)):
            one = VLMContext([ctx.input_ids[p]], [ctx.pixel_values[p]], [ctx.vit_features[p]], ctx.lengths[p : p + 1])
            # seeded from the prompt alone: which rank (and so which generator) holds it must not matter here
            seed = int((ctx.input_ids[p] * torch.arange(1, len(ctx.input_ids[p]) + 1)).sum())
            outs.append(self.vlm.generate(one, group_size, params, torch.Generator().manual_seed(seed)))
        t = max(o.ids.shape[1] for o in outs)

        def cat(name, fill):
            return torch.cat([nn.functional.pad(getattr(o, name), (0, t - o.ids.shape[1]), value=fill) for o in outs])

        return Completions(cat("ids", PAD_ID), cat("mask", False), cat("logprobs", 0.0),
                           torch.cat([o.lengths for o in outs]), torch.cat([o.finished for o in outs]))

    def completion_hidden(self, ctx, prompt_index, completion_ids, completion_mask):
        return self.vlm.completion_hidden(ctx, prompt_index, completion_ids, completion_mask)

    def output_embedding(self):
        return self.vlm.output_embedding()

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        self.vlm.set_gradient_checkpointing(enabled)

    # FSDP (tests/test_fsdp.py): the VLM's units, and these entry points registered as forward methods
    fsdp_forward_methods = ("prepare", "generate", "completion_hidden")

    def fsdp_setup(self):
        return self.vlm.fsdp_setup()


def reward_fn(prompts, comp: Completions, group_size: int):
    """Deterministic in the tokens: share of even ids, plus a bonus for stopping."""
    m = comp.mask.float()
    even = ((comp.ids % 2 == 0).float() * m).sum(1) / m.sum(1).clamp(min=1)
    stop = comp.finished.float()
    return even + 0.5 * stop, {"even": even, "stop": stop}


def micro_cfg(**kw) -> GRPOConfig:
    base = dict(steps=1, prompts_per_step=4, group_size=3, mu=2, max_new_tokens=8, temperature=0.9, beta=0.04,
                lr=1e-3, micro_batch_size=4, stop_token_ids=(STOP_ID,), progress=False, device="cpu", seed=5)
    base.update(kw)
    return GRPOConfig(**base)


def flat_params(model: nn.Module) -> torch.Tensor:
    return torch.cat([p.detach().reshape(-1) for p in model.parameters()])


def test_micro_vlm_grpo_steps_bf16_checkpointing_and_context_reuse(monkeypatch):
    # bf16 even on a CPU without native bf16 units, where autocast would otherwise fall back to fp32
    monkeypatch.setattr("grpo_core.train_common.bf16_native", lambda device_type: True)
    policy = ReplayPolicy(build_micro())
    before = flat_params(policy)
    hist = grpo_train(policy, make_prompts(4), reward_fn, micro_cfg(steps=2, bf16=True, gradient_checkpointing=True),
                      env=DistEnv())
    assert policy.prepare_calls == 2  # one context per step, reused by rollout, old, ref and both updates
    assert all(torch.isfinite(torch.tensor(list(m.values()))).all() for m in hist)
    assert (flat_params(policy) - before).abs().max() > 1e-4  # it trained
    assert hist[1]["train/kl"] > 0  # the policy moved away from the frozen reference
    for key in ("reward/even_mean", "reward/stop_std", "completion/truncated_frac", "train/clip_frac",
                "train/entropy", "perf/tokens_per_s", "reward/zero_std_frac", "train/grad_norm", "train/lr"):
        assert key in hist[0], key
