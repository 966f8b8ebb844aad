"""Qwen2-style decoder LM. Module names equal the HF `Qwen2ForCausalLM` checkpoint keys. The other InternVL2 LMs,
Phi-3 (InternVL2-4B, `vlm.phi3`) and InternLM2 (InternVL2-2B, `vlm.internlm2`), subclass these classes with their
own projections, names and RoPE, and share the attention core (`attend`) and the forward.

RMSNorm, RoPE (theta configurable), grouped-query attention through SDPA, SwiGLU MLP, optional q/k/v bias,
tied or untied head. One forward serves three callers:
  * a plain full-sequence forward (`kv=None`);
  * decoding G completions per prompt into a preallocated cache (`kv=GroupKV`, no grad): each prompt's prefilled
    K/V is kept once and read once per step for all its G rows (`grouped_decode_attention`), and only the rows'
    own tokens are cached per row, written in place at `cache_pos`;
  * continuing after a computed prefix (`kv=list of (k, v)`; concatenation, so grad flows into the prefix).
Rows may have different lengths: the caller passes per-row `positions` and a boolean `key_valid` over the keys.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.utils.checkpoint import checkpoint


def check_sizes(cfg: Any, names: Sequence[str]) -> None:
    """A ValueError naming the first of a config's size fields that is not an integer >= 1 (checked before any
    size is divided by another)."""
    for name in names:
        v = getattr(cfg, name)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} is {v!r}; a model size must be an integer >= 1")


@dataclass
class Qwen2Config:
    architecture: ClassVar[str] = "Qwen2ForCausalLM"  # the HF class name, in config.json's "architectures"

    vocab_size: int = 2048  # rows of embed_tokens and lm_head
    hidden_size: int = 512
    intermediate_size: int = 1408  # SwiGLU width
    num_hidden_layers: int = 8
    num_attention_heads: int = 8
    num_key_value_heads: int = 2  # GQA: each kv head serves heads / kv_heads query heads
    head_dim: int = 0  # 0 = hidden_size // num_attention_heads
    rope_theta: float = 1e6
    rms_norm_eps: float = 1e-6
    max_position_embeddings: int = 4096  # the context; prompts + completions must fit
    qkv_bias: bool = True  # Qwen2 has bias on q/k/v, none on o
    tie_word_embeddings: bool = False

    def __post_init__(self) -> None:
        check_sizes(self, ("vocab_size", "hidden_size", "intermediate_size", "num_hidden_layers", "num_attention_heads",
                           "num_key_value_heads", "max_position_embeddings"))
        if self.head_dim == 0:
            self.head_dim = self.hidden_size // self.num_attention_heads
        if self.num_attention_heads % self.num_key_value_heads:
            raise ValueError(
                f"num_attention_heads {self.num_attention_heads} is not a multiple of "
                f"num_key_value_heads {self.num_key_value_heads}"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_hf(cls, cfg: dict[str, Any]) -> Qwen2Config:
        """From an HF Qwen2 config.json (transformers 4.x keeps rope_theta at top level, 5.x in rope_parameters)."""
        rope = cfg.get("rope_parameters") or {}
        if (rope.get("rope_type") or "default") != "default" or cfg.get("rope_scaling"):
            raise ValueError(f"config.json: rope scaling {rope or cfg.get('rope_scaling')} is not supported")
        if cfg.get("use_sliding_window"):
            raise ValueError("config.json: use_sliding_window=true is not supported")
        theta = rope.get("rope_theta", cfg.get("rope_theta", 10000.0))
        try:
            return cls(
                **hf_sizes(cfg),
                rope_theta=float(theta),
                rms_norm_eps=cfg.get("rms_norm_eps", 1e-6),
                max_position_embeddings=cfg.get("max_position_embeddings", 32768),
                qkv_bias=True,
                tie_word_embeddings=cfg.get("tie_word_embeddings", False),
            )
        except KeyError as e:
            raise ValueError(f"config.json: missing key {e} for a Qwen2 model") from None


def hf_sizes(cfg: dict[str, Any]) -> dict[str, int]:
    """The size fields of an HF decoder config.json that Qwen2, Phi-3 and InternLM2 share (a missing one raises
    KeyError, which each from_hf names)."""
    return {
        "vocab_size": cfg["vocab_size"],
        "hidden_size": cfg["hidden_size"],
        "intermediate_size": cfg["intermediate_size"],
        "num_hidden_layers": cfg["num_hidden_layers"],
        "num_attention_heads": cfg["num_attention_heads"],
        "num_key_value_heads": cfg.get("num_key_value_heads") or cfg["num_attention_heads"],
        "head_dim": cfg.get("head_dim") or 0,
    }


@dataclass
class GroupKV:
    """Decoding cache for `group` completions of each of P prompts (row p*group+g belongs to prompt p).

    The prompts' prefilled K/V are held once per prompt ([P, Hkv, L, D] per layer, contiguous, never copied per row),
    with `prefix_bias` [P, 1, 1, L] (0 on a real token, -inf on padding); each row's own tokens go into `k` / `v`
    ([B, Hkv, Tnew, D] per layer, B = P*group), written in place at slot `cache_pos` = the decoding step. Against a
    cache holding every row's copy of its prompt, this one is about `group` times smaller and a decoding step
    reads each prompt's keys once instead of `group` times: decoding attention is bound by those reads (BENCHMARKS.md,
    "Generation")."""

    prefix_k: list[torch.Tensor]
    prefix_v: list[torch.Tensor]
    prefix_bias: torch.Tensor
    k: list[torch.Tensor]
    v: list[torch.Tensor]
    group: int

    @classmethod
    def for_prompts(cls, kvs: Sequence[tuple[torch.Tensor, torch.Tensor]], valid: torch.Tensor, group: int,
                    max_new: int) -> GroupKV:
        """kvs: each layer's prefilled (k, v) [P, Hkv, L, D]; valid [P, L] bool, which key slots hold a real token
        (each prompt has at least one); room for `max_new` tokens per row."""
        k0 = kvs[0][0]
        p, n_kv, _, d = k0.shape
        shape = (p * group, n_kv, max_new, d)
        bias = torch.zeros(valid.shape, dtype=torch.float32, device=valid.device).masked_fill(~valid, float("-inf"))
        # contiguous once here, else every step's matmul would copy a prefill's [B, T, Hkv, D]-strided K/V
        return cls([k.contiguous() for k, _ in kvs], [v.contiguous() for _, v in kvs], bias[:, None, None],
                   [k0.new_zeros(shape) for _ in kvs], [k0.new_zeros(shape) for _ in kvs], group)


def _rows(x: torch.Tensor, group: int) -> torch.Tensor:
    """[P, Hkv, G*r, X] (a prompt's G rows' r query heads side by side) -> [P*G, Hkv, r, X]."""
    p, n_kv, gr, n = x.shape
    return x.view(p, n_kv, group, gr // group, n).transpose(1, 2).reshape(p * group, n_kv, gr // group, n)


def _groups(x: torch.Tensor, group: int) -> torch.Tensor:
    """[P*G, Hkv, r, X] -> [P, Hkv, G*r, X], the inverse of `_rows`."""
    b, n_kv, r, n = x.shape
    return x.view(b // group, group, n_kv, r, n).transpose(1, 2).reshape(b // group, n_kv, group * r, n)


def grouped_decode_attention(q: torch.Tensor, prefix_k: torch.Tensor, prefix_v: torch.Tensor,
                             prefix_bias: torch.Tensor, k: torch.Tensor, v: torch.Tensor, group: int) -> torch.Tensor:
    """One decoding step's attention for `group` rows per prompt, over their prompt's keys and their own.

    q [B, Hq, 1, D] (after RoPE; B = P*group, row p*group+g of prompt p); prefix_k / prefix_v [P, Hkv, L, D], one
    per prompt; prefix_bias [P, 1, 1, L] float (0 or -inf); k / v [B, Hkv, T, D], each row's own tokens, all
    visible. Hq = Hkv * r: query head h reads kv head h // r. -> [B, Hq, 1, D], softmax(q k^T / sqrt(D)) v over the
    L + T keys. The prompt part runs as one matmul per prompt with all its rows' queries stacked, so its keys are
    read once; the two parts' softmax terms are combined with a shared running max. Scores and the softmax sums
    are fp32 (as HF's eager attention), the two value products run in the inputs' dtype."""
    b, n_heads, _, d = q.shape
    n_kv = k.shape[1]
    r, scale = n_heads // n_kv, d ** -0.5
    q = q.reshape(b, n_kv, r, d)  # [B, Hkv, r, D]
    s_pre = torch.matmul(_groups(q, group), prefix_k.transpose(-1, -2)).float() * scale + prefix_bias  # [P,Hkv,G*r,L]
    s_own = torch.matmul(q, k.transpose(-1, -2)).float() * scale  # [B, Hkv, r, T]
    m = torch.maximum(_rows(s_pre.amax(-1, keepdim=True), group), s_own.amax(-1, keepdim=True))  # [B, Hkv, r, 1]
    e_pre = (s_pre - _groups(m, group)).exp()  # [P, Hkv, G*r, L]
    e_own = (s_own - m).exp()  # [B, Hkv, r, T]
    den = _rows(e_pre.sum(-1, keepdim=True), group) + e_own.sum(-1, keepdim=True)  # [B, Hkv, r, 1]
    out = _rows(torch.matmul(e_pre.to(prefix_v.dtype), prefix_v), group).float() \
        + torch.matmul(e_own.to(v.dtype), v).float()  # [B, Hkv, r, D]
    return (out / den).to(q.dtype).reshape(b, n_heads, 1, d)


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float) -> None:
        super().__init__()
        self.weight = nn.Parameter(torch.ones(dim))
        self.eps = eps

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        # Normalise in fp32 like HF, so bf16 runs match its rounding.
        xf = x.float()
        xf = xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)
        return self.weight * xf.to(x.dtype)


def rope_cos_sin(positions: torch.Tensor, head_dim: int, theta: float, dtype) -> tuple[torch.Tensor, torch.Tensor]:
    """positions [B, T] -> cos, sin [B, 1, T, D], computed in fp32 (as HF does) and cast to `dtype`."""
    inv_freq = 1.0 / (theta ** (torch.arange(0, head_dim, 2, dtype=torch.float, device=positions.device) / head_dim))
    freqs = positions[..., None].float() * inv_freq  # [B, T, D/2]
    emb = torch.cat((freqs, freqs), dim=-1)[:, None]  # [B, 1, T, D]
    return emb.cos().to(dtype), emb.sin().to(dtype)


def _rotate_half(x: torch.Tensor) -> torch.Tensor:
    x1, x2 = x.chunk(2, dim=-1)
    return torch.cat((-x2, x1), dim=-1)


def attention_mask(key_valid: torch.Tensor, q_pos: torch.Tensor) -> torch.Tensor:
    """Boolean SDPA mask [B, 1, Tq, Tk]: key slot s is visible to the query in slot q_pos[t] if s <= q_pos[t]
    and the slot holds a real token. A query on a padding slot still sees itself, so no row is all -inf.

    key_valid: [B, Tk] bool; q_pos: [Tq] long, the cache slot of each query.
    """
    slots = torch.arange(key_valid.shape[1], device=key_valid.device)
    causal = slots[None, :] <= q_pos[:, None]  # [Tq, Tk]
    own = slots[None, :] == q_pos[:, None]
    return ((causal[None] & key_valid[:, None, :]) | own[None])[:, None]


def attend(q, k, v, cos, sin, mask, kv, layer: int, cache_pos: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The attention core every decoder here shares, after its own projections.

    q [B, Hq, Tq, D], k and v [B, Hkv, T, D], before RoPE -> (out [B, Tq, Hq*D], the layer's full k and v). The
    queries are the last Tq <= T of the T new tokens (`keep_last` of `Qwen2Model.forward`: the other tokens are
    only keys here); cos and sin [B, 1, T, D] and mask [B, 1, T, Tk] cover all T. The new k and v go after the
    prefix list's (k, v), or stand alone (kv None); with a GroupKV (one decoding step, T = 1) into its rows' own slot
    `cache_pos`, and the k and v returned are then the new ones.
    """
    b, n_heads, tq, _ = q.shape
    n_kv, t = k.shape[1], k.shape[2]
    if tq < t:
        mask = None if mask is None else mask[:, :, t - tq:]
        q = q * cos[:, :, t - tq:] + _rotate_half(q) * sin[:, :, t - tq:]
    else:
        q = q * cos + _rotate_half(q) * sin
    k = k * cos + _rotate_half(k) * sin
    if isinstance(kv, GroupKV):
        if t != 1:
            raise ValueError(f"a GroupKV cache decodes one token per row at a time, got {t}")
        kv.k[layer][:, :, cache_pos] = k[:, :, 0]
        kv.v[layer][:, :, cache_pos] = v[:, :, 0]
        out = grouped_decode_attention(q, kv.prefix_k[layer], kv.prefix_v[layer], kv.prefix_bias,
                                       kv.k[layer][:, :, : cache_pos + 1], kv.v[layer][:, :, : cache_pos + 1], kv.group)
        return out.transpose(1, 2).reshape(b, 1, -1), k, v
    if kv is not None:
        pk, pv = kv[layer]
        k, v = torch.cat((pk, k), dim=2), torch.cat((pv, v), dim=2)
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=n_heads != n_kv)
    return out.transpose(1, 2).reshape(b, tq, -1), k, v


class Qwen2Attention(nn.Module):
    def __init__(self, cfg: Qwen2Config) -> None:
        super().__init__()
        self.n_heads, self.n_kv, self.head_dim = cfg.num_attention_heads, cfg.num_key_value_heads, cfg.head_dim
        self.q_proj = nn.Linear(cfg.hidden_size, self.n_heads * self.head_dim, bias=cfg.qkv_bias)
        self.k_proj = nn.Linear(cfg.hidden_size, self.n_kv * self.head_dim, bias=cfg.qkv_bias)
        self.v_proj = nn.Linear(cfg.hidden_size, self.n_kv * self.head_dim, bias=cfg.qkv_bias)
        self.o_proj = nn.Linear(self.n_heads * self.head_dim, cfg.hidden_size, bias=False)

    def forward(self, x, cos, sin, mask, kv, layer: int, cache_pos: int, keep: int = 0):
        """keep > 0: only the last `keep` tokens query (the others are keys only); the output is then [B, keep, H]."""
        b, t, _ = x.shape
        tq = keep or t
        q = self.q_proj(x[:, t - tq:]).view(b, tq, self.n_heads, self.head_dim).transpose(1, 2)  # [B, Hq, Tq, D]
        k = self.k_proj(x).view(b, t, self.n_kv, self.head_dim).transpose(1, 2)  # [B, Hkv, T, D]
        v = self.v_proj(x).view(b, t, self.n_kv, self.head_dim).transpose(1, 2)
        out, k, v = attend(q, k, v, cos, sin, mask, kv, layer, cache_pos)
        return self.o_proj(out), k, v


class Qwen2MLP(nn.Module):
    def __init__(self, cfg: Qwen2Config) -> None:
        super().__init__()
        self.gate_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.up_proj = nn.Linear(cfg.hidden_size, cfg.intermediate_size, bias=False)
        self.down_proj = nn.Linear(cfg.intermediate_size, cfg.hidden_size, bias=False)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.down_proj(F.silu(self.gate_proj(x)) * self.up_proj(x))


class Qwen2DecoderLayer(nn.Module):
    attn_cls: type[nn.Module] = Qwen2Attention
    mlp_cls: type[nn.Module] = Qwen2MLP

    def __init__(self, cfg: Qwen2Config) -> None:
        super().__init__()
        self.input_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.self_attn = type(self).attn_cls(cfg)
        self.post_attention_layernorm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.mlp = type(self).mlp_cls(cfg)

    def forward(self, x, cos, sin, mask, kv, layer: int, cache_pos: int, keep: int = 0):
        """x [B, T, H] -> (x [B, keep or T, H], k, v): with keep > 0 the other tokens stop after their K/V."""
        a, k, v = self.self_attn(self.input_layernorm(x), cos, sin, mask, kv, layer, cache_pos, keep)
        x = (x[:, -keep:] if keep else x) + a
        x = x + self.mlp(self.post_attention_layernorm(x))
        return x, k, v


class Qwen2Model(nn.Module):
    """The decoder stack. Phi-3 and InternLM2 (`vlm.phi3`, `vlm.internlm2`) subclass it with their own layers, RoPE
    and, for InternLM2, the embedding's name; `forward` is the one all three run."""

    layer_cls: type[nn.Module] = Qwen2DecoderLayer

    def __init__(self, cfg: Qwen2Config) -> None:
        super().__init__()
        self.cfg = cfg
        self.embed_tokens = nn.Embedding(cfg.vocab_size, cfg.hidden_size)
        self.layers = nn.ModuleList(type(self).layer_cls(cfg) for _ in range(cfg.num_hidden_layers))
        self.norm = RMSNorm(cfg.hidden_size, cfg.rms_norm_eps)
        self.gradient_checkpointing = False

    def rope(self, positions: torch.Tensor, dtype: torch.dtype) -> tuple[torch.Tensor, torch.Tensor]:
        """positions [B, T] -> cos, sin [B, 1, T, D]."""
        return rope_cos_sin(positions, self.cfg.head_dim, self.cfg.rope_theta, dtype)

    def forward(
        self,
        embeds: torch.Tensor,
        positions: torch.Tensor,
        key_valid: torch.Tensor | None,
        kv: GroupKV | list[tuple[torch.Tensor, torch.Tensor]] | None = None,
        cache_pos: int = 0,
        keep_last: int = 0,
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """embeds [B, T, H]; positions [B, T] (RoPE position of each row's token); key_valid [B, Tk] over all key
        slots seen by this call (cache/prefix slots, then these T). Queries occupy slots cache_pos .. cache_pos+T-1
        (with a prefix list, cache_pos must equal the prefix length). With a GroupKV, key_valid is None (the cache
        holds its prompts' key mask, and each row sees all its own tokens) and cache_pos is the decoding step.

        Returns the final-normed hidden states [B, T, H] and each layer's full (k, v) [B, Hkv, Tk, D]. keep_last > 0:
        only the hidden states of the last `keep_last` tokens, [B, keep_last, H]; the final layer then runs the
        other tokens only as far as their K/V (a prefill reads one hidden state per prompt: its last token's, and
        the rest of the final layer's work on the prompt, about a quarter of a 4-layer model's, is saved).
        """
        t = embeds.shape[1]
        if not 0 <= keep_last <= t:
            raise ValueError(f"keep_last {keep_last} is outside 0 .. {t}, the tokens of this call")
        cos, sin = self.rope(positions, embeds.dtype)
        if isinstance(kv, GroupKV):
            mask = None
        else:
            if key_valid is None:
                raise ValueError("key_valid is None; only a GroupKV cache decodes without one")
            if key_valid.shape[1] != cache_pos + t:
                raise ValueError(f"key_valid covers {key_valid.shape[1]} slots, expected cache_pos+T = {cache_pos + t}")
            mask = attention_mask(key_valid, torch.arange(cache_pos, cache_pos + t, device=embeds.device))
        x, kvs = embeds, []
        use_ckpt = self.gradient_checkpointing and torch.is_grad_enabled() and not isinstance(kv, GroupKV)
        last = len(self.layers) - 1
        for i, layer in enumerate(self.layers):
            keep = keep_last if i == last else 0
            if use_ckpt:
                x, k, v = checkpoint(layer, x, cos, sin, mask, kv, i, cache_pos, keep, use_reentrant=False)
            else:
                x, k, v = layer(x, cos, sin, mask, kv, i, cache_pos, keep)
            kvs.append((k, v))
        return self.norm(x), kvs


class Qwen2ForCausalLM(nn.Module):
    model_cls: type[Qwen2Model] = Qwen2Model
    head_key, embed_key = "lm_head.weight", "model.embed_tokens.weight"  # state-dict keys (a tied head shares)

    def __init__(self, cfg: Qwen2Config) -> None:
        super().__init__()
        self.cfg = cfg
        self.model = type(self).model_cls(cfg)
        self.lm_head = nn.Linear(cfg.hidden_size, cfg.vocab_size, bias=False)
        self.tie_weights()

    def tie_weights(self) -> None:
        if self.cfg.tie_word_embeddings:
            self.lm_head.weight = self.model.embed_tokens.weight

    @torch.no_grad()
    def grow_vocab(self, n: int) -> None:
        """Give ids vocab_size .. n-1 embedding (and, untied, head) rows, each the mean of the existing rows: the
        usual start for special tokens added to a pretrained vocabulary."""
        old = self.cfg.vocab_size
        if n <= old:
            return
        for m in (self.model.embed_tokens, None if self.cfg.tie_word_embeddings else self.lm_head):
            if m is None:
                continue
            w = m.weight
            m.weight = nn.Parameter(torch.cat((w, w.mean(0, keepdim=True).expand(n - old, -1))),
                                    requires_grad=w.requires_grad)
            if isinstance(m, nn.Embedding):
                m.num_embeddings = n
            else:
                m.out_features = n
        self.cfg.vocab_size = n
        self.tie_weights()
