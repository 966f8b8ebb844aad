"""GRPO math as small pure functions: advantages, ratio, clipped surrogate, k3 KL and loss aggregation.

Shapes: B = completion rows (P prompts x G samples, row `p * G + g` belongs to prompt `p`), T = completion tokens.
Every aggregation divides by a denominator the caller passes in: the count over the *whole optimizer step*
(all micro-batches, all ranks). Summing the per-micro-batch losses of one step, and summing gradients across
ranks, then gives exactly the loss of the full batch on one device (see `loss_denominator`).

The normalisations follow huggingface/trl `grpo_trainer.py` (REFERENCE.md section 6); tests compare against those
formulas written out independently.
"""

from __future__ import annotations

import torch

LOSS_TYPES = ("grpo", "dapo", "dr_grpo")
SCALE_REWARDS = ("group", "batch", "none")
BASELINES = ("mean", "median")


def same_stratum(strata: torch.Tensor, group_size: int) -> torch.Tensor:
    """[B] int -> [P, G, G] float: 1 where rows i and j of a group share a stratum (the diagonal included), so
    `.sum(2)` is each row's stratum size."""
    s = strata.view(-1, group_size)  # [P, G]
    return (s[:, :, None] == s[:, None, :]).float()  # [P, G, G]


def group_advantages(
    rewards: torch.Tensor,  # [B] float
    group_size: int,
    scale: str = "group",
    eps: float = 1e-4,
    batch_std: float | None = None,
    strata: torch.Tensor | None = None,  # [B] int, optional
    baseline: str = "mean",
) -> tuple[torch.Tensor, torch.Tensor]:
    """Group-relative advantages A = (r - mean_G) / (std_G + eps) and the zero-variance flag of each group.

    - std is Bessel-corrected (n - 1), as torch.std and TRL.
    - `eps` is the std floor: |A| <= |r - mean| / eps, so a near-constant group cannot blow up. 1e-4 is TRL's.
    - `scale`: "group" divides by each group's std, "batch" by one std over the batch (`batch_std` when the batch
      spans ranks, else this batch's), "none" keeps only the mean baseline (A = r - mean_G, as nanochat).
    - A group whose rewards are all exactly equal gets A = 0 (not round-off noise); it carries no signal.
    - `strata`: a row is compared only with the rows of its group in the same stratum. The baseline is that
      stratum's mean (the scale stays the whole group's std), and a row alone in its stratum gets A = 0. The
      advantages of each stratum then sum to zero. Where every stratum opens with a token of its own (a label) and
      the logits are free, the update gives the label no gradient and learns within each stratum; in a network the
      label shares weights with the tokens after it, whose updates can still move it. Where a stratum's first
      token also carries a choice inside it, rewarding the better choice still raises that stratum's share: the
      log-sum-exp of its openings rises (tests/test_strata_branch.py). drive-r1 passes the CoT mode here, and each
      mode opens with its own label (`data.cot.short_cot`).
    - `baseline`: "mean" (GRPO's), or "median": the group's (or the stratum's) median, the mean of the two middle
      rewards where the count is even. One bad rollout then lowers its own advantage and not the baseline, so it
      does not lift every other rollout of its group; the advantages no longer sum to zero. The scale is the same std.

    Returns (advantages [B] float32, zero_std [B // group_size] bool).
    """
    if scale not in SCALE_REWARDS:
        raise ValueError(f"scale_rewards must be one of {SCALE_REWARDS}, got {scale!r}")
    if baseline not in BASELINES:
        raise ValueError(f"baseline must be one of {BASELINES}, got {baseline!r}")
    if group_size < 2:
        raise ValueError(f"group_size must be >= 2 for group-relative advantages, got {group_size}")
    if rewards.ndim != 1 or rewards.numel() % group_size:
        raise ValueError(f"rewards must be [P * {group_size}], got shape {tuple(rewards.shape)}")
    r = rewards.float().view(-1, group_size)  # [P, G]
    zero_std = r.amax(dim=1) == r.amin(dim=1)  # [P]
    alone = torch.zeros_like(r, dtype=torch.bool)  # [P, G]
    if strata is None:
        base = r.mean(dim=1, keepdim=True) if baseline == "mean" else r.quantile(0.5, dim=1, keepdim=True)  # [P, 1]
    else:
        if strata.shape != rewards.shape:
            raise ValueError(f"strata must be [{rewards.numel()}] like rewards, got shape {tuple(strata.shape)}")
        same = same_stratum(strata.to(r.device), group_size)  # [P, G, G]
        n_same = same.sum(dim=2)  # [P, G], >= 1
        if baseline == "mean":
            base = (same @ r[:, :, None]).squeeze(2) / n_same  # [P, G]: each row's stratum mean
        else:  # row i's stratum as a row of G with the other strata's rewards NaN -> [P, G]: each row's stratum median
            members = torch.where(same.bool(), r[:, None, :], torch.full_like(same, float("nan")))  # [P, G, G]
            base = members.nanquantile(0.5, dim=2)
        alone = n_same == 1
    centred = r - base  # [P, G]
    if scale == "group":
        adv = centred / (r.std(dim=1, keepdim=True) + eps)
    elif scale == "batch":
        std = float(rewards.float().std()) if batch_std is None else float(batch_std)
        adv = centred / (std + eps)
    else:
        adv = centred
    adv = torch.where(zero_std[:, None] | alone, torch.zeros_like(adv), adv)
    return adv.reshape(-1), zero_std


def log_ratio(logp: torch.Tensor, old_logp: torch.Tensor, clamp: float = 20.0) -> torch.Tensor:
    """log(pi_theta / pi_old) per token [B, T], clamped before any exp so one stale token cannot give inf."""
    return (logp - old_logp).clamp(-clamp, clamp)


def clipped_surrogate(
    logp: torch.Tensor,  # [B, T]
    old_logp: torch.Tensor,  # [B, T]
    advantages: torch.Tensor,  # [B], or [B, T] per token
    eps_low: float = 0.2,
    eps_high: float = 0.2,
    clamp: float = 20.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """PPO clipped surrogate as a loss: -min(rho * A, clip(rho, 1 - eps_low, 1 + eps_high) * A) per token.

    Returns (loss [B, T], clipped_low [B, T] bool, clipped_high [B, T] bool). A token is counted as clipped where
    the clip is what the min picks and so its gradient is zero: rho < 1 - eps_low with A < 0, or rho > 1 + eps_high
    with A > 0 (TRL's definition of its clip ratios).
    """
    ratio = torch.exp(log_ratio(logp, old_logp, clamp))  # [B, T]
    adv = (advantages[:, None] if advantages.ndim == 1 else advantages).to(ratio.dtype)  # [B, 1] or [B, T]
    unclipped = ratio * adv
    clipped = ratio.clamp(1.0 - eps_low, 1.0 + eps_high) * adv
    loss = -torch.minimum(unclipped, clipped)
    clipped_low = (ratio < 1.0 - eps_low) & (adv < 0)
    clipped_high = (ratio > 1.0 + eps_high) & (adv > 0)
    return loss, clipped_low, clipped_high


def k3_kl(logp: torch.Tensor, ref_logp: torch.Tensor, clamp: float = 20.0) -> torch.Tensor:
    """Per-token k3 estimator of KL(pi_theta || pi_ref): exp(ref - logp) - (ref - logp) - 1 >= 0, [B, T].

    The difference is clamped like the log-ratio; the clamp only bites past e^20, where the estimate is useless.
    """
    d = (ref_logp - logp).clamp(-clamp, clamp)
    return torch.exp(d) - d - 1.0


def loss_denominator(loss_type: str, n_sequences: int, n_tokens: int, max_completion_length: int) -> float:
    """The constant one optimizer step's summed loss is divided by. All counts are over the whole step.

    - grpo:    n_sequences (each sequence's token mean is summed, then divided by the sequence count);
    - dapo:    n_tokens (the token mean over the step);
    - dr_grpo: n_sequences * max_completion_length (a constant, as Dr. GRPO / TRL's `dr_grpo`).
    Counts below 1 are raised to 1 so an empty step gives a zero loss, not NaN.
    """
    if loss_type == "grpo":
        d = n_sequences
    elif loss_type == "dapo":
        d = n_tokens
    elif loss_type == "dr_grpo":
        d = n_sequences * max_completion_length
    else:
        raise ValueError(f"loss_type must be one of {LOSS_TYPES}, got {loss_type!r}")
    return float(max(d, 1))


def aggregate_loss(
    per_token_loss: torch.Tensor,  # [B, T]
    mask: torch.Tensor,  # [B, T] bool
    loss_type: str,
    denominator: float,
) -> torch.Tensor:
    """This micro-batch's share of the step loss (a scalar): summed over micro-batches it is the step loss.

    grpo sums each sequence's token mean; dapo and dr_grpo sum tokens. Both are then divided by `denominator`
    from `loss_denominator`. Masked positions are zeroed with `where`, so a NaN there cannot leak in.
    """
    m = mask.to(per_token_loss.dtype)
    masked = torch.where(mask, per_token_loss, torch.zeros_like(per_token_loss))
    if loss_type == "grpo":
        total = (masked.sum(dim=1) / m.sum(dim=1).clamp(min=1.0)).sum()
    elif loss_type in ("dapo", "dr_grpo"):
        total = masked.sum()
    else:
        raise ValueError(f"loss_type must be one of {LOSS_TYPES}, got {loss_type!r}")
    return total / denominator


def masked_sum(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Sum of x over True positions of mask (NaN-safe on masked-out positions)."""
    return torch.where(mask, x, torch.zeros_like(x)).sum()


def grpo_token_loss(
    logp: torch.Tensor,  # [B, T] current policy, with grad
    old_logp: torch.Tensor,  # [B, T] rollout-time policy, no grad
    ref_logp: torch.Tensor | None,  # [B, T] frozen reference, no grad; None when beta == 0
    advantages: torch.Tensor,  # [B], or [B, T] per token
    mask: torch.Tensor,  # [B, T] bool
    beta: float = 0.04,
    eps_low: float = 0.2,
    eps_high: float = 0.2,
    clamp: float = 20.0,
    kl_weight: torch.Tensor | None = None,  # [B, T] float, optional
    kl_ratio_correction: bool = False,
) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """Per-token GRPO loss [B, T] = clipped surrogate + beta * w * k3, plus masked *sums* for exact metric reduction.

    `kl_weight` (w, default 1 everywhere) scales the KL term token by token, so that chosen tokens are held closer to
    the reference than the rest. `kl_ratio_correction` multiplies the KL term by the token's ratio
    rho = pi_theta / pi_old, with its gradient (DeepSeek-V3.2's unbiased reverse-KL gradient; TRL's
    `use_bias_correction_kl`): on-policy rho is 1 but d(rho * k3) = k3 * dlogp + dk3. The sums (`kl`, `clip_low`,
    `clip_high`, `tokens`) are detached and unweighted; divide by the reduced `tokens` for means.
    """
    loss, low, high = clipped_surrogate(logp, old_logp, advantages, eps_low, eps_high, clamp)
    sums: dict[str, torch.Tensor] = {}
    if beta != 0.0:
        if ref_logp is None:
            raise ValueError("beta != 0 needs reference log-probs")
        kl = k3_kl(logp, ref_logp, clamp)
        term = kl * torch.exp(log_ratio(logp, old_logp, clamp)) if kl_ratio_correction else kl
        loss = loss + beta * (term if kl_weight is None else term * kl_weight)
        sums["kl"] = masked_sum(kl.detach(), mask)
    else:
        sums["kl"] = logp.new_zeros(())
    sums["clip_low"] = (low & mask).sum().to(logp.dtype)
    sums["clip_high"] = (high & mask).sum().to(logp.dtype)
    sums["tokens"] = mask.sum().to(logp.dtype)
    return loss, sums
