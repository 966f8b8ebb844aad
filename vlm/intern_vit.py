"""InternViT-style vision encoder. Module names equal the InternVL2 checkpoint keys under `vision_model.`.

Conv patch embedding, a CLS token and a learned position embedding (bicubic-interpolated to other grids);
pre-norm blocks with fused qkv (bias), layer scale ls1/ls2 and an exact-GELU MLP; no final norm.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint

from .qwen2 import check_sizes


@dataclass
class InternViTConfig:
    image_size: int = 448  # native size; the position embedding is learned for (image_size / patch_size)^2 patches
    patch_size: int = 14
    hidden_size: int = 1024
    num_hidden_layers: int = 24
    num_attention_heads: int = 16
    intermediate_size: int = 4096
    layer_norm_eps: float = 1e-6
    initializer_factor: float = 1.0  # layer-scale init; InternVL uses 1.0 (0.1 in its ViT-6B)

    def __post_init__(self) -> None:
        check_sizes(self, ("image_size", "patch_size", "hidden_size", "num_hidden_layers", "num_attention_heads",
                           "intermediate_size"))
        if self.image_size % self.patch_size:
            raise ValueError(f"image_size {self.image_size} is not a multiple of patch_size {self.patch_size}")
        if self.hidden_size % self.num_attention_heads:
            raise ValueError(f"hidden_size {self.hidden_size} is not divisible by {self.num_attention_heads} heads")

    @property
    def grid(self) -> int:
        return self.image_size // self.patch_size

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_internvl(cls, cfg: dict[str, Any]) -> InternViTConfig:
        """From the `vision_config` block of a released InternVL2 config.json."""
        if cfg.get("qk_normalization"):
            raise ValueError("config.json: vision_config.qk_normalization=true is not supported")
        if cfg.get("norm_type", "layer_norm") != "layer_norm":
            raise ValueError(f"config.json: vision_config.norm_type {cfg['norm_type']!r} is not supported")
        keys = ("image_size", "patch_size", "hidden_size", "num_hidden_layers", "num_attention_heads",
                "intermediate_size", "layer_norm_eps", "initializer_factor")
        return cls(**{k: cfg[k] for k in keys if k in cfg})


def interpolate_pos_embed(pos: torch.Tensor, grid: int, new_h: int, new_w: int) -> torch.Tensor:
    """Patch position embedding [1, grid*grid, C] -> [1, new_h*new_w, C], bicubic, align_corners=False, in fp32
    (as InternVL does, so pretrained weights see the positions they were trained with)."""
    c = pos.shape[-1]
    p = pos.float().reshape(1, grid, grid, c).permute(0, 3, 1, 2)  # [1, C, g, g]
    p = F.interpolate(p, size=(new_h, new_w), mode="bicubic", align_corners=False)
    return p.reshape(1, c, new_h * new_w).permute(0, 2, 1).to(pos.dtype)


class InternVisionEmbeddings(nn.Module):
    def __init__(self, cfg: InternViTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.hidden_size
        self.class_embedding = nn.Parameter(torch.randn(1, 1, c))
        self.patch_embedding = nn.Conv2d(3, c, kernel_size=cfg.patch_size, stride=cfg.patch_size)
        self.position_embedding = nn.Parameter(torch.randn(1, cfg.grid**2 + 1, c))

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """pixel_values [N, 3, H, W] -> [N, 1 + h*w, C]."""
        x = self.patch_embedding(pixel_values.to(self.patch_embedding.weight.dtype))  # [N, C, h, w]
        n, c, h, w = x.shape
        x = x.flatten(2).transpose(1, 2)  # [N, h*w, C]
        cls = self.class_embedding.expand(n, 1, c).to(x.dtype)
        pos = self.position_embedding
        pos = torch.cat((pos[:, :1], interpolate_pos_embed(pos[:, 1:], self.cfg.grid, h, w)), dim=1)
        return torch.cat((cls, x), dim=1) + pos.to(x.dtype)


class InternAttention(nn.Module):
    def __init__(self, cfg: InternViTConfig) -> None:
        super().__init__()
        self.n_heads = cfg.num_attention_heads
        self.qkv = nn.Linear(cfg.hidden_size, 3 * cfg.hidden_size, bias=True)  # rows: q, then k, then v
        self.proj = nn.Linear(cfg.hidden_size, cfg.hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, c = x.shape
        qkv = self.qkv(x).reshape(b, n, 3, self.n_heads, c // self.n_heads).permute(2, 0, 3, 1, 4)
        out = F.scaled_dot_product_attention(qkv[0], qkv[1], qkv[2])  # [B, heads, N, D]
        return self.proj(out.transpose(1, 2).reshape(b, n, c))


class InternMLP(nn.Module):
    def __init__(self, cfg: InternViTConfig) -> None:
        super().__init__()
        self.fc1 = nn.Linear(cfg.hidden_size, cfg.intermediate_size)
        self.fc2 = nn.Linear(cfg.intermediate_size, cfg.hidden_size)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(F.gelu(self.fc1(x)))  # exact erf GELU


class InternVisionEncoderLayer(nn.Module):
    def __init__(self, cfg: InternViTConfig) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.attn = InternAttention(cfg)
        self.ls1 = nn.Parameter(cfg.initializer_factor * torch.ones(cfg.hidden_size))
        self.norm2 = nn.LayerNorm(cfg.hidden_size, eps=cfg.layer_norm_eps)
        self.mlp = InternMLP(cfg)
        self.ls2 = nn.Parameter(cfg.initializer_factor * torch.ones(cfg.hidden_size))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.attn(self.norm1(x)) * self.ls1
        return x + self.mlp(self.norm2(x)) * self.ls2


class InternVisionEncoder(nn.Module):
    def __init__(self, cfg: InternViTConfig) -> None:
        super().__init__()
        self.layers = nn.ModuleList(InternVisionEncoderLayer(cfg) for _ in range(cfg.num_hidden_layers))
        self.gradient_checkpointing = False

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers:
            if self.gradient_checkpointing and torch.is_grad_enabled():
                x = checkpoint(layer, x, use_reentrant=False)
            else:
                x = layer(x)
        return x


class InternVisionModel(nn.Module):
    def __init__(self, cfg: InternViTConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.embeddings = InternVisionEmbeddings(cfg)
        self.encoder = InternVisionEncoder(cfg)

    def forward(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """[N, 3, H, W] -> last hidden state [N, 1 + h*w, C] (CLS first)."""
        return self.encoder(self.embeddings(pixel_values))
