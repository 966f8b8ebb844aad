"""Completion log-probs from final hidden states and the LM-head weight, without a [B, T, V] log-softmax.

Only completion positions (mask True) are computed. Rows are processed `chunk` tokens at a time: each chunk's
logits [chunk, V] live only inside the chunk, in forward and again in backward (recomputed), so peak memory is
O(chunk * V) instead of O(B * T * V). log p = z[target] - logsumexp(z), with z = (h @ W^T) / temperature in fp32.
The temperature is one number, or one per token (a [N] tensor: a grammar block sampled at its own temperature).

With a token constraint (`allowed` [S, V] bool and each token's automaton state [N]), z is -inf wherever the state
forbids a token, so the log-probs are those of the constrained policy, the one a grammar-masked sampler draws from
(`vlm.grammar`). The mask rows are gathered per chunk as well: O(chunk * V) more, never [N, V].
"""

from __future__ import annotations

import torch

Temperature = float | torch.Tensor  # one for every token, or [N] (one per token)


def _logits(h: torch.Tensor, weight: torch.Tensor, temperature: Temperature) -> torch.Tensor:
    # [n, H] x [V, H] -> [n, V], then fp32 (fp64 stays fp64 so gradcheck works) before dividing by temperature
    # (a float, or [n, 1]).
    z = h @ weight.to(h.dtype).t()
    return z.to(torch.promote_types(z.dtype, torch.float32)) / temperature


def _chunk_t(temperature: Temperature, s: int, chunk: int) -> Temperature:
    # the temperature of rows s : s + chunk: a float, or [n, 1]
    return temperature if isinstance(temperature, float) else temperature[s : s + chunk, None]


def _masked(z: torch.Tensor, allowed: torch.Tensor | None, states: torch.Tensor | None, s: int, chunk: int):
    # z [n, V] -> z with the tokens its rows' states forbid at -inf (unchanged without a constraint)
    if allowed is None:
        return z
    return z.masked_fill(~allowed[states[s : s + chunk]], float("-inf"))


class _ChunkedTokenLogProb(torch.autograd.Function):
    @staticmethod
    def forward(ctx, h, weight, targets, temperature, chunk, allowed, states):  # h [N, H], weight [V, H], targets [N]
        with torch.autocast(h.device.type, enabled=False):
            out_dtype = torch.promote_types(h.dtype, torch.float32)
            logp = torch.empty(h.shape[0], dtype=out_dtype, device=h.device)  # [N]
            entropy = torch.empty_like(logp)  # [N]
            lse = torch.empty_like(logp)  # [N]
            for s in range(0, h.shape[0], chunk):
                z = _masked(_logits(h[s : s + chunk], weight, _chunk_t(temperature, s, chunk)), allowed, states, s,
                            chunk)  # [n, V]
                lse_c = torch.logsumexp(z, dim=-1)  # [n]
                lse[s : s + chunk] = lse_c
                logp[s : s + chunk] = z.gather(1, targets[s : s + chunk, None]).squeeze(1) - lse_c
                p = torch.exp(z - lse_c[:, None])
                entropy[s : s + chunk] = lse_c - (p * z.clamp(min=torch.finfo(z.dtype).min)).sum(dim=-1)
        ctx.save_for_backward(h, weight, targets, lse)
        ctx.temperature, ctx.chunk, ctx.allowed, ctx.states = temperature, chunk, allowed, states
        ctx.mark_non_differentiable(entropy)
        return logp, entropy

    @staticmethod
    def backward(ctx, grad_logp, _grad_entropy):  # grad_logp [N]
        h, weight, targets, lse = ctx.saved_tensors
        t, chunk = ctx.temperature, ctx.chunk
        grad_h = torch.empty_like(h) if ctx.needs_input_grad[0] else None
        grad_w = torch.zeros(weight.shape, dtype=lse.dtype, device=weight.device) if ctx.needs_input_grad[1] else None
        with torch.autocast(h.device.type, enabled=False):
            for s in range(0, h.shape[0], chunk):
                hc, g = h[s : s + chunk], grad_logp[s : s + chunk]
                tc = _chunk_t(t, s, chunk)
                z = _masked(_logits(hc, weight, tc), ctx.allowed, ctx.states, s, chunk)  # [n, V]
                # d logp / d z = onehot(target) - softmax(z); the 1/T comes from z = raw / T.
                dz = torch.exp(z - lse[s : s + chunk, None]).mul_(-g[:, None])
                dz.scatter_add_(1, targets[s : s + chunk, None], g[:, None])
                dz.div_(tc)
                if grad_h is not None:
                    grad_h[s : s + chunk] = (dz.to(h.dtype) @ weight.to(h.dtype)).to(h.dtype)
                if grad_w is not None:
                    grad_w += dz.t() @ hc.to(dz.dtype)
        return grad_h, (grad_w.to(weight.dtype) if grad_w is not None else None), None, None, None, None, None


def token_logprobs(
    hidden: torch.Tensor,  # [N, H]
    weight: torch.Tensor,  # [V, H]
    targets: torch.Tensor,  # [N] long
    temperature: Temperature = 1.0,  # or [N]
    chunk: int = 1024,
    allowed: torch.Tensor | None = None,  # [S, V] bool: which tokens each automaton state allows
    states: torch.Tensor | None = None,  # [N] long: the state each target token is drawn in
) -> tuple[torch.Tensor, torch.Tensor]:
    """log softmax(h W^T / T)[target] per row and the entropy of that distribution: ([N] fp32, [N] fp32, no grad).
    With `allowed` and `states`, the softmax runs over the tokens the row's state allows only. A [N] temperature
    gives each row its own."""
    if hidden.ndim != 2 or targets.shape != hidden.shape[:1]:
        raise ValueError(f"hidden must be [N, H] and targets [N], got {tuple(hidden.shape)}, {tuple(targets.shape)}")
    if weight.ndim != 2 or weight.shape[1] != hidden.shape[1]:
        raise ValueError(f"weight must be [V, {hidden.shape[1]}], got {tuple(weight.shape)}")
    if isinstance(temperature, torch.Tensor):
        if temperature.shape != targets.shape:
            raise ValueError(f"a per-token temperature must be [N] = {tuple(targets.shape)}, got "
                             f"{tuple(temperature.shape)}")
        if temperature.numel() and not bool((temperature > 0).all()):
            raise ValueError("temperature must be > 0 on every token")
        temperature = temperature.to(device=hidden.device, dtype=torch.promote_types(hidden.dtype, torch.float32))
    elif temperature <= 0:
        raise ValueError(f"temperature must be > 0, got {temperature}")
    else:
        temperature = float(temperature)
    if (allowed is None) != (states is None):
        raise ValueError("allowed and states go together")
    if allowed is not None and (allowed.ndim != 2 or allowed.shape[1] != weight.shape[0]
                                or states.shape != targets.shape):
        raise ValueError(f"allowed must be [S, {weight.shape[0]}] and states [N], got {tuple(allowed.shape)}, "
                         f"{tuple(states.shape)}")
    return _ChunkedTokenLogProb.apply(hidden, weight, targets, temperature, int(chunk), allowed, states)


def completion_logprobs(
    hidden: torch.Tensor,  # [B, T, H]: hidden[b, t] predicts ids[b, t]
    weight: torch.Tensor,  # [V, H]
    ids: torch.Tensor,  # [B, T] long
    mask: torch.Tensor,  # [B, T] bool
    temperature: Temperature = 1.0,  # or [B, T]
    chunk: int = 1024,
    allowed: torch.Tensor | None = None,  # [S, V] bool
    states: torch.Tensor | None = None,  # [B, T] long: each token's automaton state
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-token log-probs and entropies of the completion tokens: ([B, T] fp32, [B, T] fp32), 0 where mask is False.
    With `allowed` and `states`, under the constrained policy (`token_logprobs`); a [B, T] temperature gives each
    token its own."""
    if hidden.shape[:2] != ids.shape or mask.shape != ids.shape:
        raise ValueError(
            f"hidden {tuple(hidden.shape)}, ids {tuple(ids.shape)} and mask {tuple(mask.shape)} must agree on [B, T]"
        )
    flat_states = states[mask] if states is not None else None
    if isinstance(temperature, torch.Tensor):
        if temperature.shape != ids.shape:
            raise ValueError(f"a per-token temperature must be [B, T] = {tuple(ids.shape)}, got "
                             f"{tuple(temperature.shape)}")
        temperature = temperature[mask]
    logp_flat, ent_flat = token_logprobs(hidden[mask], weight, ids[mask], temperature, chunk, allowed,
                                         flat_states)  # [N], [N]
    logp = hidden.new_zeros(ids.shape, dtype=logp_flat.dtype).masked_scatter(mask, logp_flat)
    entropy = hidden.new_zeros(ids.shape, dtype=ent_flat.dtype).masked_scatter(mask, ent_flat)
    return logp, entropy
