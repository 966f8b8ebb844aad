"""The InternVL-style VLM: `vision_model` (InternViT) -> pixel shuffle -> `mlp1` -> `language_model` (Qwen2 as in
InternVL2-1B, InternLM2 as in 2B or Phi-3 as in 4B; `LM_CLASSES`).

Children and their keys equal the released InternVL2 checkpoints, so those load with a strict key check. With
`vision=None` it is a text-only LM (an HF Qwen2 directory loads this way).

The VLM implements the `grpo_core.policy.Policy` protocol structurally: prepare / generate / completion_hidden /
output_embedding (+ set_gradient_checkpointing).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Sequence

import einops
import torch
from torch import nn

from . import sampler
from .image import tile_budget
from .intern_vit import InternVisionModel, InternViTConfig
from .internlm2 import InternLM2Config, InternLM2ForCausalLM
from .phi3 import Phi3Config, Phi3ForCausalLM
from .qwen2 import Qwen2Config, Qwen2ForCausalLM

# config.json's "lm_architecture" -> (config class, LM class); the names are the HF classes'.
LM_CLASSES: dict[str, tuple[type[Qwen2Config], type[Qwen2ForCausalLM]]] = {
    c.architecture: (c, m) for c, m in ((Qwen2Config, Qwen2ForCausalLM), (Phi3Config, Phi3ForCausalLM),
                                        (InternLM2Config, InternLM2ForCausalLM))
}


@dataclass
class VLMConfig:
    lm: Qwen2Config = field(default_factory=Qwen2Config)  # or a subclass: Phi3Config, InternLM2Config
    vision: InternViTConfig | None = None  # None = text-only LM
    downsample_ratio: float = 0.5  # pixel shuffle: each 2x2 patch block becomes one LM token
    img_context_token_id: int = -1  # the <IMG_CONTEXT> id whose embeddings are replaced by image features
    pad_token_id: int = 0
    stop_token_ids: tuple[int, ...] = ()  # default stop tokens (e.g. <|im_end|>, <|endoftext|>)
    # The planner text this checkpoint was trained on: digits after the point in each waypoint it reads and writes
    # (`data.text.format_points`). 2 (GPT-Driver's) for a checkpoint whose config does not say.
    waypoint_decimals: int = 2
    cv_plan_prompt: bool = False  # its planning prompt ends with the constant-velocity plan (data.text)
    # A completion's first `jump_token_id` and all after it take RoPE positions from the prompt's length +
    # `jump_position` on, whatever came before (-1: off, every token at its natural position). With the
    # <trajectory> token and 0, the waypoints after a CoT of any length sit where a no-CoT answer's do, at a fixed
    # offset from the prompt they copy from (docs/EXPERIMENTS.md, "What a CoT costs the numbers").
    jump_token_id: int = -1
    jump_position: int = -1
    chat_template: str = "chatml"  # vlm.tokenizer.CHAT_TEMPLATES: "chatml" (InternVL2-1B, 2B) or "phi3" (4B)
    # InternVL's dynamic tiling (`vlm.image.dynamic_preprocess`): a prompt's images share `max_tiles` ViT tiles,
    # each image cut into at most max(1, max_tiles // n_images) of them, plus a thumbnail of the whole image when
    # it has more than one and `use_thumbnail` (InternVL's fine-tune rule, internvl_chat_finetune.py; the
    # released config.json's max_dynamic_patch / use_thumbnail). 1 = one tile per image, the image resized.
    max_tiles: int = 1
    use_thumbnail: bool = True

    def tiles_per_image(self, n_images: int) -> int:
        """The tile budget of each of a prompt's `n_images` images (before the thumbnail)."""
        return tile_budget(self.max_tiles, n_images)

    @property
    def image_tokens_per_image(self) -> int:
        """LM tokens per image at the native image size: (image_size / patch / 2)^2 after pixel shuffle."""
        if self.vision is None:
            return 0
        side = int(self.vision.grid * self.downsample_ratio)
        return side * side

    def to_dict(self) -> dict[str, Any]:
        return {
            "architecture": ARCHITECTURE,
            "lm_architecture": self.lm.architecture,
            "lm": self.lm.to_dict(),
            "vision": None if self.vision is None else self.vision.to_dict(),
            "downsample_ratio": self.downsample_ratio,
            "img_context_token_id": self.img_context_token_id,
            "pad_token_id": self.pad_token_id,
            "stop_token_ids": list(self.stop_token_ids),
            "waypoint_decimals": self.waypoint_decimals,
            "cv_plan_prompt": self.cv_plan_prompt,
            "chat_template": self.chat_template,
            "jump_token_id": self.jump_token_id,
            "jump_position": self.jump_position,
            "max_tiles": self.max_tiles,
            "use_thumbnail": self.use_thumbnail,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> VLMConfig:
        arch = d.get("lm_architecture", Qwen2Config.architecture)
        if arch not in LM_CLASSES:
            raise ValueError(f"config.json: lm_architecture {arch!r} is not one of {sorted(LM_CLASSES)}")
        # Values are taken as written: vlm.checkpoint.read_config names one of the wrong type ("no" is not a bool).
        try:
            return cls(
                lm=LM_CLASSES[arch][0](**d["lm"]),
                vision=None if d.get("vision") is None else InternViTConfig(**d["vision"]),
                downsample_ratio=d.get("downsample_ratio", 0.5),
                img_context_token_id=d.get("img_context_token_id", -1),
                pad_token_id=d.get("pad_token_id", 0),
                stop_token_ids=tuple(d.get("stop_token_ids", ())),
                waypoint_decimals=d.get("waypoint_decimals", 2),
                cv_plan_prompt=d.get("cv_plan_prompt", False),
                chat_template=d.get("chat_template", "chatml"),
                jump_token_id=d.get("jump_token_id", -1),
                jump_position=d.get("jump_position", -1),
                max_tiles=d.get("max_tiles", 1),
                use_thumbnail=d.get("use_thumbnail", True),
            )
        except TypeError as e:  # an unknown field name inside lm / vision
            raise ValueError(f"config.json: {e}") from None


ARCHITECTURE = "DriveR1VLM"


def preset(name: str, vocab_size: int | None = None, image_size: int | None = None, text_only: bool = False) -> VLMConfig:
    """Named sizes. `micro`: for tests, a forward well under a second on CPU. `tiny`: the CPU demo's LM (hidden 256,
    4 layers). `tiny-deep`: `tiny` with twice the LM layers (8), about twice its training time, for the model-size
    check (docs/EXPERIMENTS.md). `small`: LM hidden 512, 8 layers, vocab 2048 -- the size of the speed anchor in
    REFERENCE.md section 6."""
    if name == "micro":
        lm = Qwen2Config(vocab_size=512, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024)
        vit = InternViTConfig(image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=2,
                              num_attention_heads=2, intermediate_size=64)
    elif name in ("tiny", "tiny-deep"):  # tiny: the CPU demo's default, trains in minutes on 2 cores
        lm = Qwen2Config(vocab_size=1024, hidden_size=256, intermediate_size=704,
                         num_hidden_layers=4 if name == "tiny" else 8,
                         num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=2048)
        vit = InternViTConfig(image_size=112, patch_size=14, hidden_size=128, num_hidden_layers=3,
                              num_attention_heads=2, intermediate_size=512)
    elif name == "small":
        lm = Qwen2Config(vocab_size=2048, hidden_size=512, intermediate_size=1408, num_hidden_layers=8,
                         num_attention_heads=8, num_key_value_heads=2, max_position_embeddings=4096)
        vit = InternViTConfig(image_size=112, patch_size=14, hidden_size=192, num_hidden_layers=4,
                              num_attention_heads=3, intermediate_size=768)
    else:
        raise ValueError(f"unknown preset {name!r}; choose 'micro', 'tiny', 'tiny-deep' or 'small'")
    if vocab_size is not None:
        lm.vocab_size = vocab_size
    if image_size is not None:
        vit = InternViTConfig(**{**vit.to_dict(), "image_size": image_size})
    return VLMConfig(lm=lm, vision=None if text_only else vit)


def pixel_shuffle(x: torch.Tensor, ratio: float = 0.5) -> torch.Tensor:
    """InternVL ps_version v2 at ratio 0.5: [N, h, w, C] -> [N, h/2, w/2, 4C], token (i, j) holding the channels
    [x(2i,2j), x(2i,2j+1), x(2i+1,2j), x(2i+1,2j+1)] (the order the released projector weights expect)."""
    if ratio != 0.5:
        raise ValueError(f"only downsample_ratio 0.5 is supported (got {ratio})")
    if x.shape[1] % 2 or x.shape[2] % 2:
        raise ValueError(f"pixel shuffle needs an even patch grid, got {x.shape[1]}x{x.shape[2]}")
    return einops.rearrange(x, "n (i m) (j k) c -> n i j (m k c)", m=2, k=2)


def splice_image_embeds(embeds: torch.Tensor, image_mask: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Replace the embeddings at image-context positions by image features, in order.

    embeds [B, T, H]; image_mask [B, T] bool; features [N, H] (all images of the batch, row-major order).
    """
    n_tokens = int(image_mask.sum())
    if n_tokens != features.shape[0]:
        raise ValueError(
            f"the prompts hold {n_tokens} image-context tokens but the images give {features.shape[0]} features"
        )
    if n_tokens == 0:
        return embeds
    return embeds.masked_scatter(image_mask[..., None], features.to(embeds.dtype))


@dataclass
class VLMPrompt:
    input_ids: list[int]
    pixel_values: torch.Tensor | None = None  # [n_images, 3, H, W], normalised; None = text-only

    def pixels(self) -> torch.Tensor | None:
        """The images `prepare` encodes: `pixel_values`. A subclass may load them here instead, when a batch needs
        them, so that a dataset's prompts need not hold every image at once."""
        return self.pixel_values

    def prefetch(self) -> None:
        """Start loading the images `pixels` will return, in the background, if this prompt loads them at all (a
        subclass that reads files does; these already hold theirs)."""


@dataclass
class VLMContext:
    """What `prepare` computed once for a batch of prompts."""

    input_ids: list[torch.Tensor]  # per prompt [L_p] long
    pixel_values: list[torch.Tensor | None]  # per prompt, kept to recompute features when the ViT trains
    vit_features: list[torch.Tensor | None]  # per prompt [n_images, tokens, 4C] (before mlp1), no grad; None until
    # first needed when the ViT trains (training recomputes them with grad, so an eager no-grad pass would be wasted)
    lengths: torch.Tensor  # [P] long
    # `vit_features` belong to the vision encoder that prepared the context (the first to use it, when built by
    # hand). Another model that scores the same prompts (GRPO's reference) keeps its own features here, keyed by its
    # encoder's weight storage: once a trainable ViT has moved the two no longer agree. A reference that shares the
    # frozen encoder's weights (`grpo_core.grpo.frozen_shared_copy`) has the same key and reuses the features.
    owner: int | None = None
    other_features: dict[int, list[torch.Tensor | None]] = field(default_factory=dict)

    def features_of(self, key: int) -> list[torch.Tensor | None]:
        """The per-prompt ViT feature cache of the encoder with this key (`VLM.vision_key`)."""
        if self.owner is None:
            self.owner = key
        if key == self.owner:
            return self.vit_features
        return self.other_features.setdefault(key, [None] * len(self.input_ids))


class VLM(nn.Module):
    def __init__(self, cfg: VLMConfig) -> None:
        super().__init__()
        self.cfg = cfg
        if cfg.vision is not None:
            vc = 4 * cfg.vision.hidden_size  # channels after pixel shuffle
            h = cfg.lm.hidden_size
            self.vision_model = InternVisionModel(cfg.vision)
            self.mlp1 = nn.Sequential(nn.LayerNorm(vc, eps=1e-5), nn.Linear(vc, h), nn.GELU(), nn.Linear(h, h))
        else:
            self.vision_model = None
            self.mlp1 = None
        self.language_model = LM_CLASSES[cfg.lm.architecture][1](cfg.lm)

    def init_weights(self, std: float = 0.02, generator: torch.Generator | None = None) -> VLM:
        """Random init as HF does for Qwen2 (normal(0, std) matrices, zero biases, unit norms), for fresh models."""
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Embedding, nn.Conv2d)):
                nn.init.normal_(m.weight, 0.0, std, generator=generator)
                if getattr(m, "bias", None) is not None:
                    nn.init.zeros_(m.bias)
        if self.vision_model is not None:
            emb = self.vision_model.embeddings
            nn.init.normal_(emb.class_embedding, 0.0, std, generator=generator)
            nn.init.normal_(emb.position_embedding, 0.0, std, generator=generator)
        return self

    # ---- building blocks -------------------------------------------------------------------------------------
    def vit_features(self, pixel_values: torch.Tensor) -> torch.Tensor:
        """[N, 3, H, W] -> [N, tokens, 4C]: last ViT layer, CLS dropped, pixel-shuffled."""
        if self.vision_model is None:
            raise ValueError("this model has no vision encoder (text-only), but images were given")
        x = self.vision_model(pixel_values)[:, 1:]  # [N, h*w, C]
        side = int(round(x.shape[1] ** 0.5))
        if side * side != x.shape[1]:
            raise ValueError(f"images must be square; got {pixel_values.shape[-2]}x{pixel_values.shape[-1]}")
        x = pixel_shuffle(x.reshape(x.shape[0], side, side, -1), self.cfg.downsample_ratio)
        return x.flatten(1, 2)

    def vision_frozen(self) -> bool:
        return self.vision_model is None or not any(p.requires_grad for p in self.vision_model.parameters())

    def embed(self, input_ids: torch.Tensor, valid: torch.Tensor, vit_feats: torch.Tensor | None) -> torch.Tensor:
        """Token embeddings [B, T, H] with projected image features spliced at <IMG_CONTEXT> positions.

        vit_feats: [N_images, tokens, 4C] for all images of the batch in order, or None.
        """
        embeds = self.language_model.model.embed_tokens(input_ids)
        image_mask = (input_ids == self.cfg.img_context_token_id) & valid
        if vit_feats is None:
            feats = embeds.new_zeros(0, embeds.shape[-1])
        else:
            feats = self.mlp1(vit_feats.to(embeds.dtype)).flatten(0, 1)
        return splice_image_embeds(embeds, image_mask, feats)

    def forward(
        self,
        input_ids: torch.Tensor,
        attention_mask: torch.Tensor | None = None,
        pixel_values: torch.Tensor | None = None,
        prompt_lengths: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Plain full-sequence forward -> logits [B, T, V]. Padding on either side; attention_mask [B, T] 1 = real.
        For a model whose completions jump positions (`position_jump`), prompt_lengths [B] (each row's real prompt
        tokens; the completion follows them) is required: the first jump token after the prompt and every token
        after it then sit where `completion_hidden` and the sampler put them."""
        return self.language_model.lm_head(self.hidden_states(input_ids, attention_mask, pixel_values, prompt_lengths))

    def hidden_states(self, input_ids, attention_mask=None, pixel_values=None, prompt_lengths=None) -> torch.Tensor:
        valid = torch.ones_like(input_ids, dtype=torch.bool) if attention_mask is None else attention_mask.bool()
        feats = None if pixel_values is None else self.vit_features(pixel_values)
        embeds = self.embed(input_ids, valid, feats)
        hidden, _ = self.language_model.model(embeds, self.sequence_positions(input_ids, valid, prompt_lengths), valid)
        return hidden

    def sequence_positions(
        self, input_ids: torch.Tensor, valid: torch.Tensor, prompt_lengths: torch.Tensor | None = None
    ) -> torch.Tensor:
        """RoPE positions [B, T] of whole sequences (prompt then completion, padded on either side): natural, or
        for a model with a position jump, its first jump token after the prompt_lengths [B] at prompt length + k
        and the tokens after it following on."""
        pos = sampler.left_padded_positions(valid)  # [B, T]
        if self.position_jump is None:
            return pos
        if prompt_lengths is None:
            raise ValueError("this model's completions jump positions (model.trajectory_position = "
                             f"{self.cfg.jump_position}): a full-sequence forward needs prompt_lengths")
        token, k = self.position_jump
        plen = torch.as_tensor(prompt_lengths, dtype=torch.long, device=pos.device)[:, None]  # [B, 1]
        hit = (input_ids == token) & valid & (pos >= plen)  # [B, T] jump tokens in the completion
        col = torch.arange(pos.shape[1], device=pos.device)[None]
        first = torch.where(hit.any(1), hit.long().argmax(1), pos.shape[1])[:, None]  # [B, 1] column, T if none
        first_pos = pos.gather(1, first.clamp(max=pos.shape[1] - 1))  # [B, 1] its natural position
        return torch.where(col >= first, pos + plen + k - first_pos, pos)

    # ---- Policy protocol -------------------------------------------------------------------------------------
    def prefetch(self, prompts: Sequence[VLMPrompt]) -> None:
        """Let each of a coming batch's prompts start loading its images in the background (`VLMPrompt.prefetch`);
        the training loops call it for the next step while this one computes."""
        for p in prompts:
            p.prefetch()

    def prepare(self, prompts: Sequence[VLMPrompt]) -> VLMContext:
        """Token ids to tensors, and the vision encoder run once over all the prompts' images when it is frozen. A
        trainable ViT is run where the features are used: with grad in training, else once and cached."""
        if len(prompts) == 0:
            raise ValueError("prepare() needs at least one prompt")
        dev = self.language_model.lm_head.weight.device
        ids = [torch.as_tensor(p.input_ids, dtype=torch.long, device=dev) for p in prompts]
        pix = [None if x is None else x.to(dev) for x in (p.pixels() for p in prompts)]
        ctx = VLMContext(ids, pix, [None] * len(prompts), torch.tensor([len(x) for x in ids], dtype=torch.long,
                                                                         device=dev), owner=self.vision_key())
        if self.vision_frozen():
            self._encode_missing(ctx, range(len(prompts)))
        return ctx

    def vision_key(self) -> int | None:
        """Identifies this model's vision weights: equal for two models whose encoders share the storage of every
        weight; under FSDP, the encoder module itself (None for a text-only model)."""
        if self.vision_model is None:
            return None
        if self._sharded:  # FSDP frees and re-allocates the gathered weights; the encoder module itself stays
            return id(self.vision_model)
        return hash(tuple(p.data_ptr() for p in self.vision_model.parameters()))

    @staticmethod
    def _has_images(ctx: VLMContext, i: int) -> bool:
        return ctx.pixel_values[i] is not None and ctx.pixel_values[i].shape[0] > 0

    def _encode_missing(self, ctx: VLMContext, index) -> list[torch.Tensor | None]:
        """No-grad ViT features, from this model's encoder, for the prompts in `index` that have images but none
        cached for this model yet: one batch. Returns this model's cache."""
        cache = ctx.features_of(self.vision_key())
        todo = [i for i in index if self._has_images(ctx, i) and cache[i] is None]
        if todo:
            with torch.no_grad():
                out = self.vit_features(torch.cat([ctx.pixel_values[i] for i in todo]))
            for i, f in zip(todo, out.split([ctx.pixel_values[i].shape[0] for i in todo])):
                cache[i] = f
        return cache

    def _prompt_batch(self, ctx: VLMContext, index: list[int], start: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """Left-padded embeddings [P, L, H] and valid mask [P, L] for the prompts `index` of ctx, each from its
        token `start` on (the tokens before it must hold no image)."""
        ids, valid = sampler.left_pad([ctx.input_ids[i][start:] for i in index], self.cfg.pad_token_id)
        with_images = [i for i in index if self._has_images(ctx, i)]
        if not with_images:
            return self.embed(ids, valid, None), valid
        if torch.is_grad_enabled() and not self.vision_frozen():  # the ViT trains: features with grad, every pass
            feats = self.vit_features(torch.cat([ctx.pixel_values[i] for i in with_images]))  # one ViT batch
        else:
            cache = self._encode_missing(ctx, with_images)
            feats = torch.cat([cache[i] for i in with_images])
        return self.embed(ids, valid, feats), valid

    def generate(
        self,
        ctx: VLMContext,
        group_size: int,
        params: Any,
        generator: torch.Generator | None = None,
        stop_sequences: Sequence[Sequence[int]] = (),
    ) -> sampler.Completions:
        """`group_size` completions per prompt; row p*G+g belongs to prompt p. Each prompt is prefilled once, and
        the opening tokens they all share once for the batch (`_prompt_states`)."""
        with torch.no_grad():
            hidden, kvs, valid = self._prompt_states(ctx, list(range(len(ctx.input_ids))))
            return sampler.generate(self.language_model, hidden[:, -1], kvs, valid, group_size, params, generator,
                                    self.cfg.pad_token_id, stop_sequences, self.position_jump)

    @property
    def position_jump(self) -> tuple[int, int] | None:
        """(token id, k) when this model's completions jump positions (VLMConfig.jump_position), else None."""
        if self.cfg.jump_position < 0 or self.cfg.jump_token_id < 0:
            return None
        return self.cfg.jump_token_id, self.cfg.jump_position

    def completion_hidden(
        self, ctx: VLMContext, prompt_index: torch.Tensor, completion_ids: torch.Tensor, completion_mask: torch.Tensor
    ) -> torch.Tensor:
        """Final hidden states [B, Tc, H] that predict each completion token (prompt's last token, then completion
        tokens 0 .. Tc-2). Each distinct prompt's prefix is computed once, its K/V expanded to the rows, then the
        completion tokens attend to prefix + causal; the opening tokens all the prompts share (a system prompt) are
        computed once for the batch (`_prompt_states`). Grad flows when enabled. completion_mask must be a prefix
        mask (True then False), as the sampler returns it."""
        uniq, rows = torch.unique(prompt_index, return_inverse=True)
        prefix_h, kvs, valid = self._prompt_states(ctx, uniq.tolist())
        lm = self.language_model.model
        first = prefix_h[:, -1].index_select(0, rows)[:, None]  # [B, 1, H]
        tc = completion_ids.shape[1]
        if tc == 0:
            return first[:, :0]
        kv_rows = [(k.index_select(0, rows), v.index_select(0, rows)) for k, v in kvs]
        x = lm.embed_tokens(completion_ids[:, :-1])  # [B, Tc-1, H]
        pos = valid.sum(-1).index_select(0, rows)[:, None] + torch.arange(tc - 1, device=x.device)
        if self.position_jump is not None:
            pos = pos + sampler.position_jumps(completion_ids[:, :-1], *self.position_jump)
        key_valid = torch.cat((valid.index_select(0, rows), completion_mask[:, :-1].bool()), dim=1)
        rest, _ = lm(x, pos, key_valid, kv_rows, valid.shape[1])
        return torch.cat((first, rest), dim=1)

    # Prompts that open with at least this many identical text tokens run them once per batch (0 or less: never).
    shared_prefix_min = 8

    def shared_prefix_len(self, ids: Sequence[torch.Tensor]) -> int:
        """How many opening tokens every prompt of `ids` has in common, up to its first image token and leaving each
        prompt at least one token of its own; 0 below `shared_prefix_min` or for a single prompt."""
        if len(ids) < 2 or self.shared_prefix_min <= 0:
            return 0
        n = min(int(x.shape[0]) for x in ids) - 1
        if n < self.shared_prefix_min:
            return 0
        head = ids[0][:n]
        same = torch.stack([x[:n] == head for x in ids[1:]]).all(0) & (head != self.cfg.img_context_token_id)  # [n]
        s = int(same.long().cumprod(0).sum())
        return s if s >= self.shared_prefix_min else 0

    def _prompt_states(
        self, ctx: VLMContext, index: list[int]
    ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]], torch.Tensor]:
        """The LM over the prompts `index` of ctx: the final hidden state [P, 1, H] of each prompt's last token (the
        only one its callers read, so the final layer runs the other tokens only as far as their K/V:
        `Qwen2Model.forward`'s keep_last), each layer's (k, v) [P, Hkv, L, D] and the key mask [P, L] over all L key
        slots. The opening S tokens they share run once, as a [1, S] row whose K/V the prompts' own tokens continue;
        the keys are then [shared S | left padding | own tokens], and every token keeps the RoPE position it has
        alone."""
        lm = self.language_model.model
        s = self.shared_prefix_len([ctx.input_ids[i] for i in index])
        if s == 0:
            embeds, valid = self._prompt_batch(ctx, index)
            h, kvs = lm(embeds, sampler.left_padded_positions(valid), valid, keep_last=1)
            return h, kvs, valid
        head = ctx.input_ids[index[0]][None, :s]  # [1, S]
        head_valid = torch.ones_like(head, dtype=torch.bool)
        _, head_kv = lm(lm.embed_tokens(head), torch.arange(s, device=head.device)[None], head_valid, keep_last=1)
        embeds, own_valid = self._prompt_batch(ctx, index, start=s)  # [P, L-S, H]
        p = len(index)
        head_kv = [(k.expand(p, -1, -1, -1), v.expand(p, -1, -1, -1)) for k, v in head_kv]
        valid = torch.cat((head_valid.expand(p, s), own_valid), dim=1)
        h, kvs = lm(embeds, s + sampler.left_padded_positions(own_valid), valid, head_kv, s, keep_last=1)
        return h, kvs, valid

    def output_embedding(self) -> torch.Tensor:
        return self.language_model.lm_head.weight

    # FSDP (grpo_core.fsdp): the entry points that run the model without its forward.
    fsdp_forward_methods = ("prepare", "generate", "completion_hidden")

    _sharded = False  # set by fsdp_setup

    def fsdp_setup(self) -> list[nn.Module]:
        """Ready the model for FSDP and return its all-gather units: one per decoder layer. Every rank must run
        every unit alike whatever its batch holds, so the shared-prefix pass (run only when a rank's prompts share
        an opening) is turned off, and the ViT stays in the root group (a rank whose prompts have no image does not
        run it). The ViT feature cache is then keyed by the encoder module: the gathered weights' storage changes
        from one gather to the next (and a sharded reference is a copy with its own encoder)."""
        self.shared_prefix_min = 0
        self._sharded = True
        return list(self.language_model.model.layers)

    def set_gradient_checkpointing(self, enabled: bool) -> None:
        self.language_model.model.gradient_checkpointing = enabled
        if self.vision_model is not None:
            self.vision_model.encoder.gradient_checkpointing = enabled
