"""Supervised fine-tuning through the same policy path as GRPO: loss = -log p(completion tokens) at T = 1.

An example is (prompt object, completion token ids), or (prompt, ids, per-token loss weights): the prompt goes to
`policy.prepare`, the completion ids are the assistant tokens (include the end-of-turn token if the model should
learn to stop). Only those tokens carry loss, so the cross-entropy is masked to the assistant turn by construction.
The loss is the token mean over the whole optimizer step (all micro-batches, all ranks); with weights, each
token's term is scaled by its weight and the sum is still divided by the token count, so weights that average
1 keep the step size. `train/loss` stays the unweighted NLL per token. Optimizer, schedule, gradient all-reduce,
NaN guard, checkpoints and logging are the ones GRPO uses.
"""

from __future__ import annotations

import math
import time
from typing import Any, Sequence

import torch

from grpo_core.config import SFTConfig
from grpo_core.dist import DistEnv, init_distributed, reduce_sums, shard_range
from grpo_core.fsdp import check_even, local, shard
from grpo_core.logprobs import completion_logprobs
from grpo_core.losses import masked_sum
from grpo_core.numbers import NumberTokens, number_token_loss
from grpo_core.policy import prefetch
from grpo_core.train_common import (
    autocast,
    build_optimizer,
    build_scheduler,
    fsdp_param_dtype,
    guarded_update,
    maybe_save,
    micro_slices,
    start_run,
    stream_take,
    trainable_params,
)

SFTExample = tuple[Any, Sequence[int]] | tuple[Any, Sequence[int], Sequence[float]]


def pad_completions(
    completions: Sequence[Sequence[int]], pad_id: int, device: torch.device, indices: Sequence[int] | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Right-pad token lists: (ids [B, T] long, mask [B, T] bool). `indices` (each row's example index, default
    0..B-1) name examples in errors."""
    for i, c in enumerate(completions):
        if len(c) == 0:
            raise ValueError(f"SFT example {i if indices is None else indices[i]}: the completion has no tokens")
    t = max(len(c) for c in completions)
    ids = torch.full((len(completions), t), pad_id, dtype=torch.long)
    mask = torch.zeros((len(completions), t), dtype=torch.bool)
    for i, c in enumerate(completions):
        ids[i, : len(c)] = torch.as_tensor(list(c), dtype=torch.long)
        mask[i, : len(c)] = True
    return ids.to(device), mask.to(device)


def pad_weights(
    examples: Sequence[SFTExample], t: int, device: torch.device, indices: Sequence[int] | None = None
) -> torch.Tensor | None:
    """[B, t] float32 per-token loss weights, right-padded with 0; None when no example carries weights (an example
    without them weighs 1 per token). `indices` name examples in errors, as in `pad_completions`."""
    if all(len(e) < 3 for e in examples):
        return None
    w = torch.zeros((len(examples), t), dtype=torch.float32)
    for i, e in enumerate(examples):
        n = len(e[1])
        if len(e) < 3:
            w[i, :n] = 1.0
            continue
        if len(e[2]) != n:
            name = i if indices is None else indices[i]
            raise ValueError(f"SFT example {name}: {len(e[2])} loss weights for {n} completion tokens")
        w[i, :n] = torch.as_tensor(list(e[2]), dtype=torch.float32)
    return w.to(device)


def sft_train(
    policy: Any,
    examples: Sequence[SFTExample],
    cfg: SFTConfig,
    env: DistEnv | None = None,
    pad_id: int = 0,
    numbers: NumberTokens | None = None,
) -> list[dict[str, float]]:
    """Train `policy` on (prompt, completion ids[, token weights]) examples. Returns per-step metrics reduced over
    ranks. `numbers` (the vocabulary's number tokens) is needed when cfg.number_loss > 0."""
    cfg.validate()
    if cfg.number_loss > 0 and numbers is None:
        raise ValueError("number_loss > 0 needs the vocabulary's number tokens (sft_train(numbers=...))")
    env = env or init_distributed(cfg.device, cfg.dist_timeout_s)
    if cfg.fsdp:
        check_even(cfg.batch_size, env, "train.batch_size")
        shard(policy, env, fsdp_param_dtype(cfg, local(policy.output_embedding()).device))
    device = local(policy.output_embedding()).device
    if hasattr(policy, "set_gradient_checkpointing"):
        policy.set_gradient_checkpointing(cfg.gradient_checkpointing)
    elif cfg.gradient_checkpointing:
        raise ValueError("gradient_checkpointing = true but the policy has no set_gradient_checkpointing()")
    params = trainable_params(policy)
    optimizer = build_optimizer(policy, cfg)
    scheduler = build_scheduler(optimizer, cfg, cfg.steps)
    run = start_run(env, cfg, policy, optimizer, scheduler, None)
    lo, hi = shard_range(cfg.batch_size, env)
    history: list[dict[str, float]] = []

    while run.step < cfg.steps:
        t0 = time.perf_counter()
        order = stream_take(len(examples), run.cursor, cfg.batch_size, cfg.seed)[lo:hi]
        prompts = [examples[i][0] for i in order]
        ids, mask = pad_completions([examples[i][1] for i in order], pad_id, device, indices=order)
        weights = pad_weights([examples[i] for i in order], ids.shape[1], device, indices=order)
        with torch.no_grad(), autocast(device, cfg.bf16):
            ctx = policy.prepare(prompts)
        if run.step + 1 < cfg.steps:  # the next step's inputs load while this one computes
            nxt = stream_take(len(examples), run.cursor + cfg.batch_size, cfg.batch_size, cfg.seed)[lo:hi]
            prefetch(policy, [examples[i][0] for i in nxt])
        n_tok = reduce_sums(env, {"tokens": mask.sum().item()})["tokens"]
        rows = torch.arange(len(order), device=device)
        policy.train()
        nll_sum = torch.zeros((), dtype=torch.float64)
        num_sum = torch.zeros((), dtype=torch.float64)
        num_count = 0
        for sl in micro_slices(len(order), cfg.micro_batch_size):
            with autocast(device, cfg.bf16):
                t = int(mask[sl].any(dim=0).nonzero().max()) + 1  # columns past every row's end never run
                sl_ids, sl_mask = ids[sl, :t], mask[sl, :t]
                hidden = policy.completion_hidden(ctx, rows[sl], sl_ids, sl_mask)  # [b, t, H]
                weight = policy.output_embedding()  # read after the pass: under FSDP it is gathered only then
                logp, _ = completion_logprobs(hidden, weight, sl_ids, sl_mask, 1.0, cfg.logprob_chunk)  # [b, t]
                nll = -masked_sum(logp, sl_mask)
                loss = nll if weights is None else -masked_sum(logp * weights[sl, :t], sl_mask)
                if cfg.number_loss > 0:
                    where, kind, col = numbers.targets(sl_ids, sl_mask)
                    ntl = number_token_loss(hidden[where], weight, numbers, kind, col)  # [N]
                    loss = loss + cfg.number_loss * ntl.sum()
                    num_sum += ntl.detach().double().sum().cpu()
                    num_count += int(where.sum())
            (loss / n_tok).backward()
            nll_sum += nll.detach().double().cpu()
        del ctx
        lr = optimizer.param_groups[0]["lr"]
        norm, skipped = guarded_update(env, params, optimizer, scheduler, cfg, not math.isfinite(nll_sum.item()))
        run.guard.record(skipped, run.step + 1)
        r = reduce_sums(env, {"nll": nll_sum.item(), "num": num_sum.item(), "num_n": float(num_count)})
        dt = time.perf_counter() - t0
        metrics = {
            "train/loss": r["nll"] / max(n_tok, 1.0),
            "train/tokens": n_tok,
            "train/grad_norm": norm,
            "train/lr": lr,
            **({"train/number_loss": r["num"] / max(r["num_n"], 1.0)} if cfg.number_loss > 0 else {}),
            "train/skipped": float(skipped),
            "perf/step_s": dt,
            "perf/tokens_per_s": n_tok / max(dt, 1e-9),
        }
        run.step += 1
        run.cursor += cfg.batch_size
        run.logger.log(run.step, metrics)
        history.append(metrics)
        maybe_save(run, policy, optimizer, scheduler, None)
    run.logger.close()
    return history
