"""Phi-3 decoder LM, the LM of InternVL2-4B (Phi-3-mini-128k). Module names equal the HF `Phi3ForCausalLM` keys.

It is Qwen2's decoder (`vlm.qwen2`) with three differences:
  * `self_attn.qkv_proj` is one fused projection, rows [q; k; v], no bias;
  * `mlp.gate_up_proj` is one fused projection, rows [gate; up];
  * LongRoPE ("su" in older configs, "longrope" now): the inverse frequencies are divided by per-pair factors, the
    short list while a call's positions stay within `original_max_position_embeddings` and the long list past it
    (as HF chooses, by the largest position in the call), and cos / sin are scaled by the attention factor
    sqrt(1 + ln(max / original) / ln(original)) = 1.19024 for the 128k model.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from .qwen2 import Qwen2Config, Qwen2DecoderLayer, Qwen2ForCausalLM, Qwen2Model, attend, hf_sizes


@dataclass
class Phi3Config(Qwen2Config):
    architecture: ClassVar[str] = "Phi3ForCausalLM"

    rope_theta: float = 1e4
    rms_norm_eps: float = 1e-5
    qkv_bias: bool = False  # Phi-3 has no bias on qkv_proj
    # LongRoPE; empty factor lists = plain RoPE. One factor per frequency pair (head_dim / 2 of them).
    rope_short_factor: tuple[float, ...] = ()  # used while a call's positions are < original_max_position_embeddings
    rope_long_factor: tuple[float, ...] = ()  # used past it
    original_max_position_embeddings: int = 4096  # the pretraining context that picks short or long
    rope_attention_factor: float = 1.0  # cos and sin are multiplied by it
    sliding_window: int = 0  # attention window in key slots; 0 = none. Longer sequences are refused, not windowed

    def __post_init__(self) -> None:
        super().__post_init__()
        self.rope_short_factor = tuple(float(x) for x in self.rope_short_factor)
        self.rope_long_factor = tuple(float(x) for x in self.rope_long_factor)
        for name in ("rope_short_factor", "rope_long_factor"):
            n = len(getattr(self, name))
            if n not in (0, self.head_dim // 2):
                raise ValueError(f"{name} has {n} factors; head_dim {self.head_dim} needs {self.head_dim // 2}")
        if bool(self.rope_short_factor) != bool(self.rope_long_factor):
            raise ValueError("rope_short_factor and rope_long_factor must both be given, or neither")

    @classmethod
    def from_hf(cls, cfg: dict[str, Any]) -> Phi3Config:
        """From an HF Phi3 config.json: transformers 4.x writes `rope_scaling` {"type": "su" | "longrope", ...},
        5.x `rope_parameters` {"rope_type": "longrope" | "default", "rope_theta", ...}."""
        rope = dict(cfg.get("rope_parameters") or cfg.get("rope_scaling") or {})
        kind = rope.get("rope_type") or rope.get("type") or "default"
        if kind not in ("default", "su", "longrope"):
            raise ValueError(f"config.json: Phi-3 rope scaling {kind!r} is not supported (only 'su' / 'longrope')")
        if float(rope.get("partial_rotary_factor", cfg.get("partial_rotary_factor", 1.0))) != 1.0:
            raise ValueError("config.json: partial_rotary_factor != 1 is not supported")
        try:
            max_pos = cfg.get("max_position_embeddings", 4096)
            orig = rope.get("original_max_position_embeddings", cfg.get("original_max_position_embeddings", max_pos))
            short, long = (), ()
            attention = 1.0
            if kind != "default":
                short, long = tuple(rope["short_factor"]), tuple(rope["long_factor"])
                factor = rope.get("factor") or max_pos / orig
                attention = rope.get("attention_factor") or (
                    1.0 if factor <= 1.0 else math.sqrt(1 + math.log(factor) / math.log(orig)))
            return cls(
                **hf_sizes(cfg),
                rope_theta=float(rope.get("rope_theta", cfg.get("rope_theta", 10000.0))),
                rms_norm_eps=cfg.get("rms_norm_eps", 1e-5),
                max_position_embeddings=max_pos,
                qkv_bias=False,
                tie_word_embeddings=cfg.get("tie_word_embeddings", False),
                rope_short_factor=short,
                rope_long_factor=long,
                original_max_position_embeddings=int(orig),
                rope_attention_factor=float(attention),
                sliding_window=int(cfg.get("sliding_window") or 0),
            )
        except KeyError as e:
            raise ValueError(f"config.json: missing key {e} for a Phi-3 model") from None


class Phi3Attention(nn.Module):
    def __init__(self, cfg: Phi3Config) -> None:
        super().__init__()
        self.n_heads, self.n_kv, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        self.qkv_proj = nn.Linear(cfg.hidden_size, (self.n_heads + 2 * self.n_kv) * self.head_dim, bias=False)
        self.o_proj = nn.Linear(self.n_heads * self.head_dim, cfg.hidden_size, bias=False)

    def forward(self, x, cos, sin, mask, kv, layer: int, cache_pos: int, keep: int = 0):
        b, t, _ = x.shape
        qkv = self.qkv_proj(x).view(b, t, self.n_heads + 2 * self.n_kv, self.head_dim).transpose(1, 2)
        q, k, v = qkv.split((self.n_heads, self.n_kv, self.n_kv), dim=1)  # [B, Hq | Hkv | Hkv, T, D]
        q = q[:, :, t - (keep or t):]  # one fused projection: the queries of tokens that are keys only are dropped
        out, k, v = attend(q, k, v, cos, sin, mask, kv, layer, cache_pos)
        return self.o_proj(out), k, v


class Phi3MLP(nn.Module):
    def __init__(self, cfg: Phi3Config) -> None:
        super().__init__()
        self.gate_up_proj = nn.Linear(cfg.hidden_size, 2 * cfg.intermediate_size, bias=False)
        self.down_proj = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate, up = self.gate_up_proj(x).chunk(2, dim=-1)
        return self.down_proj(up * F.silu(gate))


class Phi3DecoderLayer(Qwen2DecoderLayer):
    attn_cls = Phi3Attention
    mlp_cls = Phi3MLP


class Phi3Model(Qwen2Model):
    layer_cls = Phi3DecoderLayer

    def __init__(self, cfg: Phi3Config) -> None:
        super().__init__(cfg)
        self._factors: dict[torch.device, tuple[torch.Tensor, torch.Tensor]] = {}  # made once per device

    def rope(self, positions: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.cfg
        d = c.head_dim
        inv_freq = 1.0 / (c.rope_theta ** (torch.arange(0, d, 2, dtype=torch.float, device=positions.device) / d))
        if c.rope_short_factor:
            dev = positions.device
            if dev not in self._factors:
                self._factors[dev] = tuple(torch.tensor(f, dtype=torch.float, device=dev)
                                           for f in (c.rope_short_factor, c.rope_long_factor))
            short, long = self._factors[dev]
            # A tensor, so decoding does not wait on the device; an empty call (no tokens) is short.
            orig = c.original_max_position_embeddings
            past = positions.amax() + 1 > orig if positions.numel() else torch.tensor(False, device=dev)
            inv_freq = inv_freq / torch.where(past, long, short)
        freqs = positions[..., None].float() * inv_freq  # [B, T, D/2]
        emb = torch.cat((freqs, freqs), dim=-1)[:, None]  # [B, 1, T, D]
        a = c.rope_attention_factor
        return (emb.cos() * a).to(dtype), (emb.sin() * a).to(dtype)

    def forward(self, embeds, positions, key_valid, kv=None, cache_pos: int = 0, keep_last: int = 0):
        w = self.cfg.sliding_window
        if w and key_valid.shape[1] > w:
            raise ValueError(f"{key_valid.shape[1]} key slots exceed Phi-3's sliding_window {w}; not supported")
        return super().forward(embeds, positions, key_valid, kv, cache_pos, keep_last)


class Phi3ForCausalLM(Qwen2ForCausalLM):
    model_cls = Phi3Model
