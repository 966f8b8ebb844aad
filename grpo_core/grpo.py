"""GRPO, read top to bottom: config -> init -> reference -> optimizer -> resume -> loop.

Each step: take this rank's prompts (whole groups) -> prepare once -> sample G each -> rewards -> advantages ->
old (mu > 1) and reference (beta > 0) log-probs without grad -> mu updates, each over the whole rollout batch in
micro-batches -> explicit gradient all-reduce -> clip -> AdamW. Metrics are reduced across ranks from sums.

What it leaves out: no value model, no vLLM/server generation, no sequence packing; reference KL only via k3.
"""

from __future__ import annotations

import copy
import math
import time
from typing import Any, Sequence

import torch

from grpo_core.config import GRPOConfig
from grpo_core.dist import DistEnv, init_distributed, reduce_sums, shard_range
from grpo_core.fsdp import check_even, gathered, local, shard
from grpo_core.losses import aggregate_loss, grpo_token_loss, loss_denominator, masked_sum
from grpo_core.metrics import MetricsLogger, Sums, mean_std, ratio
from grpo_core.policy import prefetch
from grpo_core.rollout import RewardFn, RolloutBatch, policy_logprobs, rollout
from grpo_core.train_common import (
    advance_schedule,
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


def _sync(device: torch.device) -> float:
    """Wall time after the device has finished queued work, so phase timings are honest on GPUs."""
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    elif device.type == "npu":
        torch.npu.synchronize(device)
    return time.perf_counter()


def rows_per_micro(cfg: GRPOConfig) -> int:
    """Micro-batch rows, rounded down to whole groups when at least one group fits.

    Rows of one group share a prompt; a micro-batch that holds whole groups runs each prompt prefix once per pass
    instead of once in each micro-batch a group straddles. The gradient does not depend on this choice.
    """
    g = cfg.group_size
    return cfg.micro_batch_size // g * g if cfg.micro_batch_size >= g else cfg.micro_batch_size


def _no_grad_logprobs(model: Any, ctx: Any, b: RolloutBatch, cfg: GRPOConfig) -> torch.Tensor:
    dtype = torch.promote_types(model.output_embedding().dtype, torch.float32)  # fp64 models keep fp64
    out = torch.zeros(b.ids.shape, dtype=dtype, device=b.ids.device)
    with torch.no_grad(), autocast(b.ids.device, cfg.bf16):
        for sl in micro_slices(b.ids.shape[0], rows_per_micro(cfg)):
            out[sl] = policy_logprobs(
                model, ctx, b.prompt_index[sl], b.ids[sl], b.gen_mask[sl], cfg.temperature, cfg.logprob_chunk,
                b.allowed, None if b.states is None else b.states[sl], cfg.grammar_temperature
            )[0]
    return out


def grpo_update(policy: Any, ctx: Any, b: RolloutBatch, cfg: GRPOConfig, denom: float, sums: Sums) -> bool:
    """Forward/backward of one optimizer update over the whole rollout batch, in micro-batches.

    Gradients accumulate in .grad; each micro-batch's loss is its share of the step loss (global `denom`), so the
    accumulated gradient does not depend on the micro-batch size. Returns True if the summed loss is non-finite.
    """
    loss_total = torch.zeros((), dtype=torch.float64)
    device = b.ids.device
    for k in ("kl", "clip_low", "clip_high", "tokens", "entropy_sum"):
        sums.add(f"train/{k}", 0.0)  # every rank reduces the same keys, even with no rows left
    for sl in micro_slices(b.ids.shape[0], rows_per_micro(cfg)):
        mask = b.loss_mask[sl]
        if not bool(mask.any()):
            continue  # nothing to learn from these rows; grads stay as they are
        with autocast(device, cfg.bf16):
            logp, entropy = policy_logprobs(
                policy, ctx, b.prompt_index[sl], b.ids[sl], b.gen_mask[sl], cfg.temperature, cfg.logprob_chunk,
                b.allowed, None if b.states is None else b.states[sl], cfg.grammar_temperature
            )
        # mu == 1: the rollout policy is the current one, so old = logp.detach() and the ratio is exactly 1.
        old = logp.detach() if b.old_logp is None else b.old_logp[sl]
        ref = None if b.ref_logp is None else b.ref_logp[sl]
        tok_loss, s = grpo_token_loss(
            logp, old, ref, b.advantages[sl], mask, cfg.beta, cfg.epsilon, cfg.eps_high, cfg.log_ratio_clamp,
            None if b.kl_weight is None else b.kl_weight[sl], cfg.kl_ratio_correction,
        )
        loss = aggregate_loss(tok_loss, mask, cfg.loss_type, denom)
        loss.backward()
        loss_total += loss.detach().double().cpu()
        for k, v in s.items():
            sums.add(f"train/{k}", v.item())
        sums.add("train/entropy_sum", masked_sum(entropy.detach(), mask).item())
    sums.add("train/loss", loss_total.item())
    return not math.isfinite(loss_total.item())


def _step_metrics(r: dict[str, float], cfg: GRPOConfig, reward_names: list[str]) -> dict[str, float]:
    m: dict[str, float] = {}
    for name in ["total", *reward_names]:
        m[f"reward/{name}_mean"], m[f"reward/{name}_std"] = mean_std(r, f"reward/{name}")
    m["reward/zero_std_frac"] = ratio(r, "groups/zero_std", "groups/n")
    if "rows/alone" in r:  # the reward function gave strata
        m["reward/strata_mixed_frac"] = ratio(r, "groups/mixed", "groups/n")
        m["reward/strata_alone_frac"] = ratio(r, "rows/alone", "completion/length.n")
    if "rows/block_alone" in r:  # the reward function gave block strata: rows whose block tokens got advantage 0
        m["reward/block_alone_frac"] = ratio(r, "rows/block_alone", "completion/length.n")
    m["completion/length_mean"], _ = mean_std(r, "completion/length")
    m["completion/truncated_frac"] = ratio(r, "completion/truncated", "completion/length.n")
    m["train/loss"] = r.get("train/loss", 0.0) / cfg.mu
    m["train/kl"] = ratio(r, "train/kl", "train/tokens")
    m["train/clip_low_frac"] = ratio(r, "train/clip_low", "train/tokens")
    m["train/clip_high_frac"] = ratio(r, "train/clip_high", "train/tokens")
    m["train/clip_frac"] = m["train/clip_low_frac"] + m["train/clip_high_frac"]
    m["train/entropy"] = ratio(r, "train/entropy_sum", "train/tokens")
    return m


def frozen_shared_copy(module: torch.nn.Module) -> torch.nn.Module:
    """A deep copy of `module` that shares its frozen parameters (requires_grad False) instead of copying them.

    They never change during training, so the reference needs no second copy (a frozen 300 M-parameter InternViT is
    0.6 GB in bf16), and a model can see that the two hold the same weights: the VLM then reuses the policy's ViT
    features for the reference instead of encoding the images again."""
    memo = {id(p): p for p in module.parameters() if not p.requires_grad}
    return copy.deepcopy(module, memo)


def grpo_train(
    policy: Any,
    prompts: Sequence[Any],
    reward_fn: RewardFn,
    cfg: GRPOConfig,
    env: DistEnv | None = None,
    ref_policy: Any | None = None,
    grammar: Any = None,
    kl_weight_fn: Any = None,
    eval_fn: Any = None,
) -> list[dict[str, float]]:
    """Train `policy` (a grpo_core.policy.Policy nn.Module, already on its device) with GRPO.

    prompts: opaque objects handed to `policy.prepare`; reward_fn(prompts, completions, group_size) ->
    (total [B], {component: [B]}), or (total, components, strata [B] int) to compare each rollout only with its
    group's rollouts of the same stratum (`losses.group_advantages`), or (total, components, strata or None,
    `rollout.BlockCredit`), with a grammar, to give the tokens drawn inside its block an advantage of their own
    (`rollout.token_advantages`). ref_policy: the frozen reference (default: a deep copy of the policy at start).
    grammar: a token automaton (`SamplingParams.grammar`): rollouts are drawn under it, and the policy, old and
    reference log-probs, the ratio and the KL are all those of the masked policies. None: the plain policy.
    With `cfg.grammar_temperature`, every pass uses that temperature on the tokens drawn inside the grammar's block.
    kl_weight_fn(ids [B, Tc], gen_mask [B, Tc], states [B, Tc] or None) -> [B, Tc] float: a per-token weight on the
    KL term (beta * w * k3), computed once per rollout; `states` are the grammar's (None without one). drive-r1 weighs
    up the token that chooses the CoT mode, and may weigh the waypoints (state != 0). None: 1 everywhere.
    eval_fn(policy) -> {name: float}: a held-out check, run under no_grad in eval mode (and the step's autocast)
    before the first step, every `cfg.eval_every` steps and after the last; it must return the same values on every
    rank (reduce inside it). Its records go to OUT_DIR/eval.jsonl with the step and `perf/eval_s`. Off when
    `cfg.eval_every` is 0 or eval_fn is None.
    Returns the per-step metrics (reduced over ranks; identical on every rank).
    """
    cfg.validate()
    if cfg.grammar_temperature is not None and grammar is None:
        raise ValueError("config key 'grammar_temperature' is the temperature inside a grammar's block, and this run "
                         "has no grammar (drive-r1: constrain_trajectory = true)")
    env = env or init_distributed(cfg.device, cfg.dist_timeout_s)
    device = local(policy.output_embedding()).device
    if cfg.gradient_checkpointing and not hasattr(policy, "set_gradient_checkpointing"):
        raise ValueError("gradient_checkpointing = true but the policy has no set_gradient_checkpointing()")
    if hasattr(policy, "set_gradient_checkpointing"):
        policy.set_gradient_checkpointing(cfg.gradient_checkpointing)
    ref = None
    if cfg.beta != 0.0:
        # Sharded, the reference is a copy of its own (FSDP gives each module its own sharded parameters).
        copy_of = copy.deepcopy if cfg.fsdp else frozen_shared_copy
        ref = ref_policy if ref_policy is not None else copy_of(policy)
        ref.requires_grad_(False).eval()
    if cfg.fsdp:
        check_even(cfg.prompts_per_step, env, "train.prompts_per_step")
        if cfg.drop_zero_std_groups:
            raise ValueError("train.fsdp = true cannot drop zero-std groups: the ranks would run different passes")
        shard(policy, env, fsdp_param_dtype(cfg, device))
        if ref is not None:
            shard(ref, env, fsdp_param_dtype(cfg, device))
    params = trainable_params(policy)
    optimizer = build_optimizer(policy, cfg)
    scheduler = build_scheduler(optimizer, cfg, cfg.steps * cfg.mu)
    run = start_run(env, cfg, policy, optimizer, scheduler, ref)
    lo, hi = shard_range(cfg.prompts_per_step, env)
    history: list[dict[str, float]] = []
    reward_names: list[str] | None = None
    eval_log = None
    if cfg.eval_every and eval_fn is not None:
        eval_log = MetricsLogger(env, cfg.out_dir, cfg.steps, run.step, progress=False, name="eval.jsonl")
        # A resumed run keeps the records up to its checkpoint (each was written before that step's save); a run
        # from step 0 starts the file afresh, as metrics.jsonl does.
        eval_log.truncate_after(run.step if run.step else -1)
        if run.step == 0:
            _held_out(policy, eval_fn, eval_log, 0, cfg, device)

    while run.step < cfg.steps:
        t0 = _sync(device)
        order = stream_take(len(prompts), run.cursor, cfg.prompts_per_step, cfg.seed)
        mine = [prompts[i] for i in order[lo:hi]]
        sums = Sums()
        policy.eval()
        with torch.no_grad(), autocast(device, cfg.bf16), gathered(policy):
            ctx = policy.prepare(mine)
            if run.step + 1 < cfg.steps:  # the next step's inputs load while this one computes
                nxt = stream_take(len(prompts), run.cursor + cfg.prompts_per_step, cfg.prompts_per_step, cfg.seed)
                prefetch(policy, [prompts[i] for i in nxt[lo:hi]])
            batch = rollout(env, policy, ctx, mine, reward_fn, cfg, run.step, sums, grammar, kl_weight_fn)
        if reward_names is None:
            reward_names = [k[len("reward/") : -len(".n")] for k in sorted(sums.s) if k.startswith("reward/")
                            and k.endswith(".n") and k != "reward/total.n"]
        t1 = _sync(device)
        if cfg.mu > 1:
            with gathered(policy):
                batch.old_logp = _no_grad_logprobs(policy, ctx, batch, cfg)
        if ref is not None:
            with gathered(ref):
                batch.ref_logp = _no_grad_logprobs(ref, ctx, batch, cfg)
        t2 = _sync(device)

        counts = reduce_sums(env, {"seqs": batch.ids.shape[0], "tokens": batch.loss_mask.sum().item()})
        denom = loss_denominator(cfg.loss_type, int(counts["seqs"]), int(counts["tokens"]), cfg.max_new_tokens)
        norms, skipped, t_fb, t_opt = [], 0, 0.0, 0.0
        lr = optimizer.param_groups[0]["lr"]  # the lr of this step's first update
        policy.train()
        for _ in range(cfg.mu):
            ta = _sync(device)
            if counts["seqs"] == 0:  # every group dropped on every rank: no update, the schedule still moves
                advance_schedule(scheduler)
                continue
            nonfinite = grpo_update(policy, ctx, batch, cfg, denom, sums)
            tb = _sync(device)
            norm, was_skipped = guarded_update(env, params, optimizer, scheduler, cfg, nonfinite)
            tc = _sync(device)
            t_fb, t_opt = t_fb + (tb - ta), t_opt + (tc - tb)
            norms.append(norm)
            skipped += was_skipped
            run.guard.record(was_skipped, run.step + 1)
        del ctx
        if cfg.ref_sync_every and ref is not None and (run.step + 1) % cfg.ref_sync_every == 0:
            ref.load_state_dict(policy.state_dict())

        reduced = reduce_sums(env, sums.s)
        t3 = _sync(device)
        metrics = _step_metrics(reduced, cfg, reward_names)
        metrics.update({
            "train/grad_norm": sum(norms) / len(norms) if norms else 0.0,
            "train/lr": lr,
            "train/skipped": float(skipped),
            "train/seqs": counts["seqs"],
            "perf/rollout_s": t1 - t0,
            "perf/old_ref_logp_s": t2 - t1,
            "perf/train_fwd_bwd_s": t_fb,
            "perf/optimizer_s": t_opt,
            "perf/step_s": t3 - t0,
            "perf/tokens_per_s": reduced["completion/tokens"] / max(t3 - t0, 1e-9),
        })
        run.step += 1
        run.cursor += cfg.prompts_per_step
        run.logger.log(run.step, metrics)
        history.append(metrics)
        if eval_log is not None and (run.step % cfg.eval_every == 0 or run.step == cfg.steps):
            _held_out(policy, eval_fn, eval_log, run.step, cfg, device)  # before the save: a checkpoint implies it
        maybe_save(run, policy, optimizer, scheduler, ref)
    run.logger.close()
    return history


def _held_out(policy: Any, eval_fn: Any, log: MetricsLogger, step: int, cfg: GRPOConfig, device) -> dict[str, float]:
    """Run `eval_fn` on the policy as it is after `step` steps and log its record."""
    t0 = _sync(device)
    was_training = policy.training
    policy.eval()
    with torch.no_grad(), autocast(device, cfg.bf16), gathered(policy):
        record = {k: float(v) for k, v in eval_fn(policy).items()}
    policy.train(was_training)
    record["perf/eval_s"] = _sync(device) - t0
    log.log(step, record)
    return record
