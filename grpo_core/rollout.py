"""One rollout batch: sample G completions per prompt, score them, turn rewards into group advantages.

The context from `policy.prepare` is made once per step by the caller and reused by the rollout, the old and
reference log-prob passes and every train pass: frozen vision features are never recomputed.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Sequence

import numpy as np
import torch

from grpo_core.config import GRPOConfig
from grpo_core.dist import DistEnv, rank_seed, reduce_sums
from grpo_core.fsdp import local
from grpo_core.logprobs import completion_logprobs
from grpo_core.losses import group_advantages, same_stratum
from grpo_core.metrics import Sums
from grpo_core.policy import Completions, SamplingParams

# reward_fn(prompts, completions, G) -> (total [B], {component: [B]}) or (total, components, strata [B] int): with
# strata, each rollout is compared only with its group's rollouts of the same stratum (losses.group_advantages).
# A fourth element, a `BlockCredit` (strata may then be None), needs a grammar: the tokens drawn inside its block
# (state != 0) then take an advantage of their own (`token_advantages`), the tokens before it the group's.
RewardFn = Callable[[list, Completions, int], tuple[Any, ...]]


@dataclass
class BlockCredit:
    """How the tokens drawn inside a grammar's block are credited, when a reward function returns one.

    strata [B] int: compare them only with their group's rollouts of the same block stratum (drive-r1: the
    meta-action the reasoning reached), so that the choice made before the block is part of their baseline.
    rewards [B]: judge them by this reward instead of the total (drive-r1: the terms the waypoints decide). A reward
    term fixed before the block is the same whatever the block's tokens are; in their advantage it is noise.
    Either may be None (the group, the total). Normalised as the total is (`scale_rewards`), by its own spread (with
    scale_rewards = "batch", block rewards by their std over the global batch)."""

    strata: Any = None
    rewards: Any = None


@dataclass
class RolloutBatch:
    """The rows the train passes use (zero-variance groups already removed when asked)."""

    prompt_index: torch.Tensor  # [B] long, row -> prompt of ctx
    ids: torch.Tensor  # [B, Tc] long
    gen_mask: torch.Tensor  # [B, Tc] bool, the generated tokens (what completion_hidden must see)
    loss_mask: torch.Tensor  # [B, Tc] bool, gen_mask minus truncated rows when mask_truncated
    advantages: torch.Tensor  # [B] float32, or [B, Tc] per token with a BlockCredit
    old_logp: torch.Tensor | None = None  # [B, Tc], only when mu > 1
    ref_logp: torch.Tensor | None = None  # [B, Tc], only when beta > 0
    allowed: torch.Tensor | None = None  # [S, V] bool, with a grammar: the tokens each automaton state allows
    states: torch.Tensor | None = None  # [B, Tc] long, with a grammar: the state each token was drawn in
    kl_weight: torch.Tensor | None = None  # [B, Tc] float, with a kl_weight_fn: each token's weight on the KL term


def _as_rewards(x: Any, n: int, what: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x, dtype=np.float64) if not isinstance(x, torch.Tensor) else x).double()
    if t.shape != (n,):
        raise ValueError(f"reward_fn returned {what} of shape {tuple(t.shape)}; expected [{n}] (one per completion)")
    return t.cpu()


def _as_strata(x: Any, n: int, what: str) -> torch.Tensor:
    t = torch.as_tensor(np.asarray(x), dtype=torch.long)
    if t.shape != (n,):
        raise ValueError(f"reward_fn returned {what} of shape {tuple(t.shape)}; expected [{n}]")
    return t


def global_std(env: DistEnv, values: torch.Tensor) -> float:
    """[B] float on this rank -> the Bessel-corrected std of every rank's values, from exact cross-rank sums."""
    r = reduce_sums(env, {"n": values.numel(), "s": values.sum().item(), "sq": (values * values).sum().item()})
    mean = r["s"] / r["n"]
    return max((r["sq"] - r["n"] * mean * mean) / max(r["n"] - 1, 1), 0.0) ** 0.5


def token_advantages(
    adv: torch.Tensor,  # [B] the advantage of the tokens before the block
    block_adv: torch.Tensor,  # [B] the advantage of the tokens inside it
    states: torch.Tensor,  # [B, Tc] long, the grammar state each token was drawn in (0 = free text)
) -> torch.Tensor:
    """[B, Tc] float32: `block_adv` where a token was drawn inside the grammar's block (state != 0), else `adv`.

    With block strata the block's tokens (drive-r1's waypoints) are compared only with the rollouts of their group
    that chose the same thing before the block (its meta-action): the choice is part of their state, so a baseline
    that conditions on it is still a baseline, and a plan that followed a wrong choice well is not pushed away from
    it. With block rewards they are judged only by the terms they can change. The tokens before the block keep the
    group's advantage of the total, so the choice itself is still learnt."""
    return torch.where(states != 0, block_adv[:, None], adv[:, None]).float()


def policy_logprobs(
    policy: Any,
    ctx: Any,
    prompt_index: torch.Tensor,  # [b]
    ids: torch.Tensor,  # [b, Tc]
    gen_mask: torch.Tensor,  # [b, Tc] bool
    temperature: float,
    chunk: int,
    allowed: torch.Tensor | None = None,  # [S, V] bool
    states: torch.Tensor | None = None,  # [b, Tc] long
    grammar_temperature: float | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token log-probs and entropies [b, Tc] of `ids` under the policy at `temperature`; 0 off the mask.
    With `allowed` and `states` (a grammar's), under the policy masked by it, the one the rollout sampled from;
    with `grammar_temperature` too, at that temperature where a token's state is not free text (state 0).

    Columns after the last generated token of these rows are never run through the model.
    """
    cols = gen_mask.any(dim=0).nonzero()
    t = int(cols.max()) + 1 if cols.numel() else 1  # no generated token at all still runs (all ranks run alike)
    hidden = policy.completion_hidden(ctx, prompt_index, ids[:, :t], gen_mask[:, :t])  # [b, t, H]
    weight = policy.output_embedding()  # read after the pass: under FSDP it is gathered only then
    temp: float | torch.Tensor = temperature
    if grammar_temperature is not None:
        if states is None:
            raise ValueError("grammar_temperature is the temperature inside a grammar's block; it needs its states")
        temp = torch.where(states[:, :t] != 0, grammar_temperature, temperature)  # [b, t]
    lp, ent = completion_logprobs(hidden, weight, ids[:, :t], gen_mask[:, :t], temp, chunk, allowed,
                                  None if states is None else states[:, :t])
    if t == ids.shape[1]:
        return lp, ent
    pad = (0, ids.shape[1] - t)
    return torch.nn.functional.pad(lp, pad), torch.nn.functional.pad(ent, pad)


def rollout(
    env: DistEnv,
    policy: Any,
    ctx: Any,
    prompts: Sequence[Any],
    reward_fn: RewardFn,
    cfg: GRPOConfig,
    step: int,
    sums: Sums,
    grammar: Any = None,
    kl_weight_fn: Any = None,
) -> RolloutBatch:
    """Sample, score and compute advantages for this rank's prompts. Adds reward/length metrics to `sums`.
    grammar: a token automaton (`SamplingParams.grammar`) the rollout is sampled under; the batch keeps each
    token's state, so that every later log-prob pass masks it the same way.
    kl_weight_fn(ids [B, Tc], gen_mask [B, Tc], states [B, Tc] or None) -> [B, Tc]: each kept row's per-token weight
    on the KL term; `states` are the grammar's (None without one)."""
    g = cfg.group_size
    device = local(policy.output_embedding()).device
    gen = torch.Generator(device=device).manual_seed(rank_seed(cfg.seed, step, env.rank))
    params = SamplingParams(
        max_new_tokens=cfg.max_new_tokens,
        temperature=cfg.temperature,
        top_p=cfg.top_p,
        top_k=cfg.top_k,
        stop_token_ids=tuple(cfg.stop_token_ids),
        grammar=grammar,
        grammar_temperature=cfg.grammar_temperature,
        greedy_first=cfg.greedy_rollout,
    )
    comp = policy.generate(ctx, g, params, gen)
    n = len(prompts) * g
    if comp.ids.shape[0] != n:
        raise ValueError(f"policy.generate returned {comp.ids.shape[0]} rows for {len(prompts)} prompts x G={g}")
    out = reward_fn(list(prompts), comp, g)
    if not isinstance(out, tuple) or len(out) not in (2, 3, 4):
        raise ValueError("reward_fn must return (total, components), (total, components, strata) or (total, "
                         "components, strata, BlockCredit)")
    total, components = out[0], out[1]
    strata = None if len(out) < 3 or out[2] is None else _as_strata(out[2], n, "strata")
    block = out[3] if len(out) == 4 else None
    if block is not None:
        if not isinstance(block, BlockCredit):
            raise ValueError(f"reward_fn's fourth element must be a BlockCredit, got {type(block).__name__}")
        if grammar is None:
            raise ValueError("reward_fn returned a BlockCredit, which needs a grammar: the block is the tokens drawn "
                             "inside it")
        block_strata = None if block.strata is None else _as_strata(block.strata, n, "block strata")
        block_rewards = None if block.rewards is None else _as_rewards(block.rewards, n, "block rewards")
    rewards = _as_rewards(total, n, "total")
    sums.add_values("reward/total", rewards)
    for name in sorted(components):
        sums.add_values(f"reward/{name}", _as_rewards(components[name], n, f"component {name!r}"))

    batch_std = global_std(env, rewards) if cfg.scale_rewards == "batch" else None
    adv, zero_std = group_advantages(rewards, g, cfg.scale_rewards, cfg.adv_eps, batch_std, strata, cfg.baseline)
    if block is not None:
        block_std = batch_std
        if block_rewards is not None and cfg.scale_rewards == "batch":
            block_std = global_std(env, block_rewards)
        block_adv, _ = group_advantages(rewards if block_rewards is None else block_rewards, g, cfg.scale_rewards,
                                        cfg.adv_eps, block_std, block_strata, cfg.baseline)
        if block_strata is not None:
            sums.add("rows/block_alone", (same_stratum(block_strata, g).sum(2) == 1).sum().item())
    sums.add("groups/zero_std", zero_std.sum().item())
    if strata is not None:  # rows alone in their stratum (advantage 0), and groups that hold more than one stratum
        s = strata.view(-1, g)
        sums.add("rows/alone", (same_stratum(strata, g).sum(2) == 1).sum().item())
        sums.add("groups/mixed", (s.amax(1) != s.amin(1)).sum().item())
    sums.add("groups/n", zero_std.numel())
    sums.add_values("completion/length", comp.lengths.float())
    sums.add("completion/truncated", (~comp.finished).sum().item())
    sums.add("completion/tokens", comp.mask.sum().item())

    keep = torch.arange(n)
    if cfg.drop_zero_std_groups:
        keep = keep[~zero_std.repeat_interleave(g)]
    keep_dev = keep.to(device)
    gen_mask = comp.mask.bool().index_select(0, keep_dev)
    loss_mask = gen_mask
    if cfg.mask_truncated:
        loss_mask = gen_mask & comp.finished.bool().index_select(0, keep_dev)[:, None]
    ids = comp.ids.index_select(0, keep_dev)
    states = None if grammar is None else grammar.states(ids)
    if block is not None:
        adv = token_advantages(adv.index_select(0, keep).to(device), block_adv.index_select(0, keep).to(device),
                               states)
    else:
        adv = adv.index_select(0, keep).to(device)
    kl_weight = None
    if kl_weight_fn is not None:
        kl_weight = torch.as_tensor(kl_weight_fn(ids, gen_mask, states), dtype=torch.float32, device=device)
        if kl_weight.shape != ids.shape:
            raise ValueError(f"kl_weight_fn returned shape {tuple(kl_weight.shape)}; expected {tuple(ids.shape)} "
                             "(one weight per completion token)")
    return RolloutBatch(
        prompt_index=(keep // g).to(device),
        ids=ids,
        gen_mask=gen_mask,
        loss_mask=loss_mask,
        advantages=adv,
        allowed=None if grammar is None else grammar.allowed.to(device),
        states=states,
        kl_weight=kl_weight,
    )
