"""InternLM2 decoder LM, the LM of InternVL2-2B (InternLM2-chat-1.8B). Module names equal its released keys:

    model.tok_embeddings, model.layers.N.{attention_norm, attention.wqkv, attention.wo, ffn_norm,
    feed_forward.w1 (gate), feed_forward.w3 (up), feed_forward.w2 (down)}, model.norm, output

It is Qwen2's decoder (`vlm.qwen2`) under other names, with one fused projection `wqkv` laid out per kv head:
its rows are `(h gs d)` with gs = heads / kv_heads + 2, each group holding that kv head's query heads, then its
key, then its value (REFERENCE.md section 2). `bias` puts a bias on wqkv and wo both. InternLM2 has no HF class
(it is remote code); `embed_tokens` and `lm_head` are aliases, so the sampler and the VLM reach it as they reach
Qwen2.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, ClassVar

import einops
import torch
import torch.nn.functional as F
from torch import nn

from .qwen2 import Qwen2Config, Qwen2ForCausalLM, Qwen2Model, RMSNorm, attend, hf_sizes, rope_cos_sin


@dataclass
class InternLM2Config(Qwen2Config):
    architecture: ClassVar[str] = "InternLM2ForCausalLM"

    rms_norm_eps: float = 1e-5
    qkv_bias: bool = False  # InternLM2's `bias`: on wqkv and wo
    # rope_scaling {"type": "linear" | "dynamic", "factor"}: "" = none. Linear divides the positions by the factor;
    # dynamic NTK changes nothing within max_position_embeddings and is refused past it.
    rope_scaling_type: str = ""
    rope_scaling_factor: float = 1.0

    def __post_init__(self) -> None:
        super().__post_init__()
        if self.rope_scaling_type not in ("", "linear", "dynamic"):
            raise ValueError(f"rope_scaling_type {self.rope_scaling_type!r}: expected '', 'linear' or 'dynamic'")

    @classmethod
    def from_hf(cls, cfg: dict[str, Any]) -> InternLM2Config:
        """From InternLM2's remote-code config.json (`bias`, `rope_scaling` {"type", "factor"} or null)."""
        scaling = cfg.get("rope_scaling") or {}
        try:
            return cls(
                **hf_sizes(cfg),
                rope_theta=float(cfg.get("rope_theta", 10000.0)),
                rms_norm_eps=cfg.get("rms_norm_eps", 1e-6),
                max_position_embeddings=cfg.get("max_position_embeddings", 2048),
                qkv_bias=bool(cfg.get("bias", True)),
                tie_word_embeddings=cfg.get("tie_word_embeddings", False),
                rope_scaling_type=scaling.get("type", ""),
                rope_scaling_factor=float(scaling.get("factor", 1.0)),
            )
        except KeyError as e:
            raise ValueError(f"config.json: missing key {e} for an InternLM2 model") from None


class InternLM2Attention(nn.Module):
    def __init__(self, cfg: InternLM2Config) -> None:
        super().__init__()
        self.n_heads, self.n_kv, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        self.wqkv = nn.Linear(cfg.hidden_size, (self.n_heads + 2 * self.n_kv) * self.head_dim, bias=cfg.qkv_bias)
        self.wo = nn.Linear(self.n_heads * self.head_dim, cfg.hidden_size, bias=cfg.qkv_bias)

    def forward(self, x, cos, sin, mask, kv, layer: int, cache_pos: int, keep: int = 0):
        groups, t = self.n_heads // self.n_kv, x.shape[1]
        qkv = einops.rearrange(self.wqkv(x), "b t (h gs d) -> b h gs t d", gs=groups + 2, d=self.head_dim)
        q = qkv[:, :, :groups, t - (keep or t):].flatten(1, 2)  # [B, Hq, Tq, D]: kv head h serves query heads
        # h*groups .. +groups-1; with keep, only the last tokens query (one fused projection computed them all)
        k, v = qkv[:, :, -2], qkv[:, :, -1]  # [B, Hkv, T, D]
        out, k, v = attend(q, k, v, cos, sin, mask, kv, layer, cache_pos)
        return self.wo(out), k, v


class InternLM2MLP(nn.Module):
    def __init__(self, cfg: InternLM2Config) -> None:
        super().__init__()
        self.w1 = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.w3 = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.w2 = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.w2(F.silu(self.w1(x)) * self.w3(x))


class InternLM2DecoderLayer(nn.Module):
    def __init__(self, cfg: InternLM2Config) -> None:
        super().__init__()
        self.attention_norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.attention = InternLM2Attention(cfg)
        self.ffn_norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.feed_forward = InternLM2MLP(cfg)

    def forward(self, x, cos, sin, mask, kv, layer: int, cache_pos: int, keep: int = 0):
        a, k, v = self.attention(self.attention_norm(x), cos, sin, mask, kv, layer, cache_pos, keep)
        x = (x[:, -keep:] if keep else x) + a
        x = x + self.feed_forward(self.ffn_norm(x))
        return x, k, v


class InternLM2Model(Qwen2Model):
    layer_cls = InternLM2DecoderLayer

    def __init__(self, cfg: InternLM2Config) -> None:
        nn.Module.__init__(self)
        self.cfg = cfg
        self.tok_embeddings = nn.Embedding(cfg.vocab_size, cfg.hidden_size)
        self.layers = nn.ModuleList(InternLM2DecoderLayer(cfg) for _ in range(cfg.num_hidden_layers))
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.gradient_checkpointing = False

    @property
    def embed_tokens(self) -> nn.Embedding:
        return self.tok_embeddings

    def rope(self, positions: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        c = self.cfg
        if c.rope_scaling_type == "linear":
            positions = positions.float() / c.rope_scaling_factor
        elif (c.rope_scaling_type == "dynamic" and positions.numel()
              and int(positions.max()) + 1 > c.max_position_embeddings):
            raise ValueError(f"positions past max_position_embeddings {c.max_position_embeddings} need InternLM2's "
                             "dynamic NTK RoPE, which is not supported")
        return rope_cos_sin(positions, c.head_dim, c.rope_theta, dtype)


class InternLM2ForCausalLM(Qwen2ForCausalLM):
    model_cls = InternLM2Model
    head_key, embed_key = "output.weight", "model.tok_embeddings.weight"

    def __init__(self, cfg: InternLM2Config) -> None:
        nn.Module.__init__(self)
        self.cfg = cfg
        self.model = InternLM2Model(cfg)
        self.output = nn.Linear(cfg.hidden_size, cfg.vocab_size, bias=False)
        self.tie_weights()

    @property
    def lm_head(self) -> nn.Linear:
        return self.output

    def tie_weights(self) -> None:
        if self.cfg.tie_word_embeddings:
            self.output.weight = self.model.tok_embeddings.weight
