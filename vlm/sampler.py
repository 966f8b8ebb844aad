"""Batched autoregressive sampling over a preallocated KV cache, with GRPO-group prefix sharing.

Each prompt is prefilled once (the opening tokens all prompts share, once for the batch: `VLM._prompt_states`), and
its K/V stays once in the cache for the G rows of its group (row p*G+g belongs to prompt p; `qwen2.GroupKV`): each
decoding step reads a prompt's keys once for all its rows (`qwen2.grouped_decode_attention`), and only the rows'
own tokens are cached per row. Every row writes the same own-token slot t at step t (one slice assignment per layer,
no per-row scatter); RoPE positions are per row. The per-step Python work is a fixed number of tensor ops,
independent of the batch size.

`SamplingParams` / `Completions` have the same fields as `grpo_core.policy`'s (vlm does not import grpo_core);
any object with those attributes is accepted as params.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Sequence

import torch

from .qwen2 import GroupKV, Qwen2ForCausalLM


@dataclass
class SamplingParams:
    max_new_tokens: int = 256
    temperature: float = 0.9
    top_p: float = 1.0
    top_k: int = 0  # 0 = off
    greedy: bool = False
    stop_token_ids: tuple[int, ...] = ()  # generation of a row ends on the first one (it is kept in the output)
    # Greedy only. [V] float: each number token's value, NaN for every other token (`Tokenizer.number_values`).
    # When given, a step whose argmax is a number token writes the number token nearest the median of the model's
    # distribution over number tokens instead (`median_number_tokens`). None = plain argmax.
    number_values: torch.Tensor | None = None
    # A `vlm.grammar.TokenGrammar`: every row's tokens are masked by its automaton state (state 0, free text, at
    # the start). The log-probs are then those of the masked distribution. None = unconstrained.
    grammar: Any = None
    # Sampling only, with a grammar: the temperature of the tokens drawn in any grammar state but free text (the
    # constrained block, drive-r1's waypoint list); the log-probs use it there too. None = `temperature` everywhere.
    grammar_temperature: float | None = None
    # Sampling only: the first row of every group is decoded greedily (argmax at each token, under the grammar when
    # there is one) and the others are sampled. Its log-probs are still those of softmax(logits / temperature), the
    # policy the others are drawn from. GRPO's `greedy_rollout`.
    greedy_first: bool = False


@dataclass
class Completions:
    ids: torch.Tensor  # [B, Tc] long; positions after the end hold the pad id
    mask: torch.Tensor  # [B, Tc] bool; True on generated tokens, the stop token included
    logprobs: torch.Tensor  # [B, Tc] float32; log softmax(logits / temperature) of each token, 0 on pad
    lengths: torch.Tensor  # [B] long
    finished: torch.Tensor  # [B] bool; True = 'stop' (stop token or sequence), False = 'length'


def sampling_temperature(params: Any) -> float:
    """The temperature whose softmax the returned log-probs use: 1 for greedy, else params.temperature.

    Log-probs are taken before top-k/top-p truncation, the way a trainer recomputes them from logits / T
    (TRL does the same); with top_p=1 and top_k=0 this is exactly the sampling distribution.
    """
    if params.greedy:
        return 1.0
    if params.temperature <= 0:
        raise ValueError(f"temperature must be > 0 when sampling (got {params.temperature}); use greedy instead")
    return float(params.temperature)


def filter_logits(scaled: torch.Tensor, top_k: int, top_p: float) -> torch.Tensor:
    """Top-k then top-p (nucleus) filtering of [B, V] logits; removed entries become -inf.

    Top-p keeps the smallest prefix of the descending-sorted distribution whose mass reaches top_p (the first
    token always stays). The sort runs only when top_p < 1.
    """
    if top_k > 0 and top_k < scaled.shape[-1]:
        kth = torch.topk(scaled, top_k, dim=-1).values[:, -1:]
        scaled = scaled.masked_fill(scaled < kth, float("-inf"))
    if top_p < 1.0:
        sorted_logits, order = torch.sort(scaled, dim=-1, descending=True)
        probs = sorted_logits.softmax(-1)
        mass_before = probs.cumsum(-1) - probs  # [B, V] mass of strictly better tokens
        drop_sorted = mass_before >= top_p
        drop = torch.zeros_like(drop_sorted).scatter(-1, order, drop_sorted)
        scaled = scaled.masked_fill(drop, float("-inf"))
    return scaled


def sample_categorical(probs: torch.Tensor, generator: torch.Generator | None) -> torch.Tensor:
    """One draw per row of probs [B, V] by inverting the CDF with one uniform per row.

    torch.multinomial draws an exponential per vocabulary entry (B*V random numbers), which on CPU cost more
    than the rest of a micro model's decode step; this needs B. Zero-probability entries are never picked.
    """
    cdf = probs.cumsum(-1)  # [B, V]
    u = torch.rand(probs.shape[0], 1, generator=generator, device=probs.device, dtype=cdf.dtype) * cdf[:, -1:]
    return torch.searchsorted(cdf, u, right=True).squeeze(-1).clamp_(max=probs.shape[-1] - 1)


def sample_tokens(
    logits: torch.Tensor,
    params: Any,
    generator: torch.Generator | None,
    numbers: tuple[torch.Tensor, torch.Tensor] | None = None,
    row_temperature: torch.Tensor | None = None,
    argmax_rows: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """logits [B, V] -> (token [B] long, its log-prob [B] float32 under softmax(logits / T)).

    numbers: `number_table(params.number_values)`; greedy rows then choose number tokens by `median_number_tokens`.
    row_temperature: [B, 1], each row's own T when sampling (`grammar_temperature`); None = the params' one.
    argmax_rows: [B] bool, when sampling: these rows take the argmax instead of a draw (`greedy_first`)."""
    temp = sampling_temperature(params)
    if row_temperature is not None and not params.greedy:
        temp = row_temperature
    scaled = logits.float() / temp
    logp_all = torch.log_softmax(scaled, dim=-1)
    if params.greedy:
        tok = scaled.argmax(-1)
        if numbers is not None:
            tok = median_number_tokens(scaled, tok, *numbers)
    else:
        tok = sample_categorical(filter_logits(scaled, params.top_k, params.top_p).softmax(-1), generator)
        if argmax_rows is not None:
            tok = torch.where(argmax_rows, scaled.argmax(-1), tok)
    return tok, logp_all.gather(-1, tok[:, None]).squeeze(-1)


def median_number_tokens(
    logits: torch.Tensor, argmax: torch.Tensor, num_ids: torch.Tensor, num_vals: torch.Tensor, keep: float = 0.05
) -> torch.Tensor:
    """Regression-aware greedy choice for number tokens (the median form of Lukasik et al., 2024, "Regression-aware
    inference with LLMs"): under an L1 loss the median of the model's distribution is the best point estimate, if
    the distribution is calibrated. Here it is applied token by token, which helps x and hurts y on the tiny demo's
    models (see `drive_r1.recipes.evaluate.generate_predictions`).

    logits [B, V]; argmax [B] long (the plain greedy choice); num_ids [N] long, the number tokens sorted by value;
    num_vals [N] float, their values (ascending). A row whose argmax is a number token and whose mass on number
    tokens is over one half gets, among the number tokens with at least `keep` x the best one's probability (so a
    spelling the model never writes there, like " 12" where it writes "12", is not chosen), the one nearest the
    median value, ties to the likelier. Every other row keeps its argmax. Returns [B] long.
    Each part of a number is its own choice: the integer token first, then the fraction given that integer.
    """
    p = logits.float().softmax(-1).index_select(-1, num_ids)  # [B, N] probability of each number token
    mass = p.sum(-1)  # [B]
    cdf = p.cumsum(-1) / mass.clamp_min(1e-12)[:, None]  # [B, N] over number tokens, ascending value
    med = num_vals[torch.searchsorted(cdf, torch.full_like(mass[:, None], 0.5)).clamp_(max=len(num_ids) - 1)]  # [B, 1]
    cand = p >= keep * p.max(-1, keepdim=True).values  # [B, N]
    dist = torch.where(cand, (num_vals[None, :] - med).abs() - 1e-6 * p, torch.inf)  # [B, N]
    pick = num_ids[dist.argmin(-1)]  # [B]
    is_num = torch.isin(argmax, num_ids)
    return torch.where(is_num & (mass > 0.5), pick, argmax)


def number_table(values: torch.Tensor, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """[V] values (NaN = not a number) -> (num_ids [N] long, num_vals [N] float32), sorted by value."""
    ids = torch.nonzero(~torch.isnan(values)).squeeze(-1)
    vals, order = values[ids].float().sort()
    return ids[order].to(device), vals.to(device)


def left_pad(seqs: Sequence[torch.Tensor], pad: int) -> tuple[torch.Tensor, torch.Tensor]:
    """1-D long tensors -> (ids [P, L] left-padded with `pad`, valid [P, L] bool)."""
    lengths = [int(s.shape[0]) for s in seqs]
    if min(lengths) == 0:
        raise ValueError("an empty prompt cannot be continued")
    length = max(lengths)
    ids = torch.full((len(seqs), length), pad, dtype=torch.long, device=seqs[0].device)
    valid = torch.zeros((len(seqs), length), dtype=torch.bool, device=seqs[0].device)
    for p, s in enumerate(seqs):  # one copy per prompt, not per token
        ids[p, length - lengths[p] :] = s
        valid[p, length - lengths[p] :] = True
    return ids, valid


def position_jumps(ids: torch.Tensor, token: int, k: int) -> torch.Tensor:
    """[B, T] long: what to add to the natural positions (prompt length + index) of completion tokens `ids`
    [B, T] so that each row's first `token` sits at its prompt's length + k and the tokens after it follow on; 0
    before it, and everywhere in a row without it. The sampler's `jump` moves the same positions as it decodes."""
    hit = ids == token  # [B, T]
    first = torch.where(hit.any(1), hit.long().argmax(1), ids.shape[1])  # [B] its index, T when absent
    after = torch.arange(ids.shape[1], device=ids.device)[None] >= first[:, None]  # [B, T]
    return torch.where(after, k - first[:, None], 0)


def left_padded_positions(valid: torch.Tensor) -> torch.Tensor:
    """valid [B, T] bool -> RoPE positions [B, T]: 0 at each row's first real token (pads get 0 too)."""
    return (valid.long().cumsum(-1) - 1).clamp(min=0)


def _stop_hits(out: torch.Tensor, t: int, stop_sequences: Sequence[torch.Tensor]) -> torch.Tensor | None:
    """Rows whose last generated tokens (out[:, :t+1]) end with one of the multi-token stop sequences."""
    hit = None
    for seq in stop_sequences:
        k = seq.shape[0]
        if t + 1 < k:
            continue
        h = (out[:, t + 1 - k : t + 1] == seq).all(-1)
        hit = h if hit is None else hit | h
    return hit


@torch.no_grad()
def generate(
    lm: Qwen2ForCausalLM,
    last_hidden: torch.Tensor,
    kvs: Sequence[tuple[torch.Tensor, torch.Tensor]],
    valid: torch.Tensor,
    group_size: int,
    params: Any,
    generator: torch.Generator | None = None,
    pad_id: int = 0,
    stop_sequences: Sequence[Sequence[int]] = (),
    jump: tuple[int, int] | None = None,
) -> Completions:
    """Sample `group_size` completions for each of P prefilled prompts (`VLM._prompt_states` runs the prefill).

    last_hidden [P, H]: the final hidden state at each prompt's last token; kvs: each layer's (k, v)
    [P, Hkv, L, D] over the prompts' L key slots; valid [P, L] bool, which slots hold a real token.
    stop_sequences: multi-token stop strings as token ids (single tokens belong in params.stop_token_ids).
    jump: (token id, k): a row's first such token and every token after it take RoPE positions from its prompt's
    length + k on, whatever came before it (`position_jumps`, which training uses on the same rows).
    """
    cfg = lm.cfg
    n_prompts = valid.shape[0]
    new = int(params.max_new_tokens)
    if new < 1:
        raise ValueError(f"max_new_tokens must be >= 1 (got {new})")
    prompt_len = valid.sum(-1)  # [P]
    longest = int(prompt_len.max())
    if longest + new > cfg.max_position_embeddings:
        raise ValueError(
            f"prompt of {longest} tokens + max_new_tokens {new} exceeds the context of "
            f"{cfg.max_position_embeddings} tokens"
        )
    if jump is not None and longest + jump[1] + new > cfg.max_position_embeddings:
        raise ValueError(f"prompt of {longest} tokens + the jump position {jump[1]} (model.trajectory_position) + "
                         f"max_new_tokens {new} exceeds the context of {cfg.max_position_embeddings} tokens")
    dev, g = valid.device, group_size
    batch = n_prompts * g

    # Each distinct prompt was prefilled once; its K/V serves its G rows from one copy.
    cache = GroupKV.for_prompts(kvs, valid, g, new)
    logits = lm.lm_head(last_hidden).repeat_interleave(g, dim=0)  # [B, V]
    del kvs, last_hidden

    pos = prompt_len.repeat_interleave(g)  # [B] RoPE position of the next token
    jumped = torch.zeros(batch, dtype=torch.bool, device=dev)  # `jump`: the row has written its jump token
    stop_ids = torch.tensor(sorted(set(params.stop_token_ids)), dtype=torch.long, device=dev)
    stop_seqs = [torch.tensor(s, dtype=torch.long, device=dev) for s in stop_sequences if len(s) > 0]
    out = torch.full((batch, new), pad_id, dtype=torch.long, device=dev)
    out_logp = torch.zeros(batch, new, dtype=torch.float32, device=dev)
    mask = torch.zeros(batch, new, dtype=torch.bool, device=dev)
    finished = torch.zeros(batch, dtype=torch.bool, device=dev)
    # Checking "all rows stopped" is a host sync; on an accelerator do it every few steps only.
    check_every = 1 if dev.type == "cpu" else 8
    values = getattr(params, "number_values", None)
    numbers = number_table(values, dev) if params.greedy and values is not None else None
    grammar = getattr(params, "grammar", None)
    block_t = getattr(params, "grammar_temperature", None)
    if block_t is not None and grammar is None:
        raise ValueError("grammar_temperature is the temperature inside a grammar's block; it needs a grammar")
    if block_t is not None and block_t <= 0:
        raise ValueError(f"grammar_temperature must be > 0, got {block_t}")
    if grammar is not None:
        grammar = grammar.to(dev)
        state = torch.zeros(batch, dtype=torch.long, device=dev)
    row_t = None
    argmax_rows = None
    if getattr(params, "greedy_first", False) and not params.greedy:
        argmax_rows = torch.arange(batch, device=dev) % g == 0  # [B]: row p*G of each prompt's group
    steps = 0
    for t in range(new):
        if grammar is not None:
            logits = grammar.mask(logits, state)
            if block_t is not None:  # [B, 1]: the block's temperature in any state but free text
                row_t = torch.where(state[:, None] != 0, block_t, sampling_temperature(params))
        tok, logp = sample_tokens(logits, params, generator, numbers, row_t, argmax_rows)
        if grammar is not None:
            state = grammar.advance(state, tok)
        alive = ~finished
        out[:, t] = torch.where(alive, tok, pad_id)
        out_logp[:, t] = torch.where(alive, logp, 0.0)
        mask[:, t] = alive
        stopped = torch.isin(tok, stop_ids)
        hits = _stop_hits(out, t, stop_seqs)
        if hits is not None:
            stopped = stopped | hits
        finished = finished | (alive & stopped)
        steps = t + 1
        if t == new - 1 or ((t + 1) % check_every == 0 and bool(finished.all())):
            break
        if jump is not None:  # the token written now is fed at its prompt's length + k, and the rest follow it
            first = (tok == jump[0]) & ~jumped
            pos = torch.where(first, pos + jump[1] - t, pos)
            jumped = jumped | first
        x = lm.model.embed_tokens(out[:, t : t + 1])  # [B, 1, H]
        hidden, _ = lm.model(x, (pos + t)[:, None], None, cache, t)
        logits = lm.lm_head(hidden[:, -1])
    mask = mask[:, :steps]
    return Completions(
        ids=out[:, :steps],
        mask=mask,
        logprobs=out_logp[:, :steps],
        lengths=mask.sum(-1),
        finished=finished,
    )
