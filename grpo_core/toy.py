"""A tiny causal LM that implements the Policy protocol in the plainest way, for tests and as a worked example.

Prompts are lists of token ids, all of one length within a `prepare` call (so no padding logic is needed).
Sampling re-runs the whole sequence every step (no KV cache): slow, obviously correct, fine at this size.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from grpo_core.policy import Completions, SamplingParams


@dataclass
class ToyConfig:
    vocab_size: int = 32
    dim: int = 32
    n_layers: int = 2
    n_heads: int = 2
    max_len: int = 64
    pad_id: int = 0


class _Block(nn.Module):
    def __init__(self, cfg: ToyConfig) -> None:
        super().__init__()
        self.n_heads = cfg.n_heads
        self.ln1, self.ln2 = nn.LayerNorm(cfg.dim), nn.LayerNorm(cfg.dim)
        self.qkv = nn.Linear(cfg.dim, 3 * cfg.dim)
        self.proj = nn.Linear(cfg.dim, cfg.dim)
        self.mlp = nn.Sequential(nn.Linear(cfg.dim, 4 * cfg.dim), nn.GELU(), nn.Linear(4 * cfg.dim, cfg.dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, T, D]
        b, t, d = x.shape
        q, k, v = self.qkv(self.ln1(x)).view(b, t, 3, self.n_heads, d // self.n_heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v, is_causal=True)  # [B, h, T, d/h]
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, d))
        return x + self.mlp(self.ln2(x))


class ToyPolicy(nn.Module):
    def __init__(self, cfg: ToyConfig | None = None) -> None:
        super().__init__()
        self.cfg = cfg = cfg or ToyConfig()
        self.embed = nn.Embedding(cfg.vocab_size, cfg.dim)
        self.pos = nn.Embedding(cfg.max_len, cfg.dim)
        self.blocks = nn.ModuleList(_Block(cfg) for _ in range(cfg.n_layers))
        self.ln_f = nn.LayerNorm(cfg.dim)
        self.head = nn.Linear(cfg.dim, cfg.vocab_size, bias=False)
        self.head.weight = self.embed.weight  # tied, as most small LMs
        # Small embeddings keep the initial next-token distribution near uniform, so samples differ.
        nn.init.normal_(self.embed.weight, 0.0, 0.1)
        nn.init.normal_(self.pos.weight, 0.0, 0.1)
        self.grad_ckpt = False
        self.prepare_calls = 0  # lets tests check the context is built once per step

    def hidden(self, ids: torch.Tensor) -> torch.Tensor:  # [B, T] -> [B, T, D]
        if ids.shape[1] > self.cfg.max_len:
            raise ValueError(f"sequence of {ids.shape[1]} tokens exceeds max_len {self.cfg.max_len}")
        x = self.embed(ids) + self.pos(torch.arange(ids.shape[1], device=ids.device))
        for blk in self.blocks:
            x = checkpoint(blk, x, use_reentrant=False) if (self.grad_ckpt and torch.is_grad_enabled()) else blk(x)
        return self.ln_f(x)

    # --- Policy protocol ---
    def prepare(self, prompts: Sequence[Sequence[int]]) -> dict:
        self.prepare_calls += 1
        lengths = {len(p) for p in prompts}
        if len(lengths) != 1:
            raise ValueError(f"ToyPolicy needs prompts of one length per batch, got lengths {sorted(lengths)}")
        return {"ids": torch.tensor([list(p) for p in prompts], dtype=torch.long, device=self.embed.weight.device)}

    @torch.no_grad()
    def generate(self, ctx: dict, group_size: int, params: SamplingParams, generator=None) -> Completions:
        seq = ctx["ids"].repeat_interleave(group_size, dim=0)  # [B, Tp]
        b, tp = seq.shape
        done = torch.zeros(b, dtype=torch.bool, device=seq.device)
        finished = torch.zeros_like(done)
        out, lps, masks = [], [], []
        temp = 1.0 if params.greedy else params.temperature
        for _ in range(params.max_new_tokens):
            logits = self.head(self.hidden(seq)[:, -1]).float() / temp  # [B, V]
            logp_all = torch.log_softmax(logits, dim=-1)
            if params.greedy:
                tok = logits.argmax(dim=-1)
            else:
                filtered = logits
                if params.top_k > 0:
                    kth = logits.topk(params.top_k, dim=-1).values[:, -1:]
                    filtered = logits.masked_fill(logits < kth, float("-inf"))
                tok = torch.multinomial(torch.softmax(filtered, dim=-1), 1, generator=generator).squeeze(1)
            live = ~done
            tok = torch.where(live, tok, torch.full_like(tok, self.cfg.pad_id))
            out.append(tok)
            masks.append(live)
            lps.append(torch.where(live, logp_all.gather(1, tok[:, None]).squeeze(1), torch.zeros_like(tok, dtype=torch.float)))
            seq = torch.cat((seq, tok[:, None]), dim=1)
            if params.stop_token_ids:
                hit = live & torch.isin(tok, torch.tensor(params.stop_token_ids, device=tok.device))
                finished |= hit
                done |= hit
            if bool(done.all()):
                break
        mask = torch.stack(masks, dim=1)
        return Completions(
            ids=torch.stack(out, dim=1), mask=mask, logprobs=torch.stack(lps, dim=1), lengths=mask.sum(1), finished=finished
        )

    def completion_hidden(self, ctx: dict, prompt_index, completion_ids, completion_mask) -> torch.Tensor:
        prompt = ctx["ids"].index_select(0, prompt_index)  # [B, Tp]
        tp, tc = prompt.shape[1], completion_ids.shape[1]
        # Right padding after a completion cannot change earlier hidden states under causal attention.
        h = self.hidden(torch.cat((prompt, completion_ids), dim=1))
        return h[:, tp - 1 : tp - 1 + tc]

    def output_embedding(self) -> torch.Tensor:
        return self.head.weight

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        self.grad_ckpt = enabled
