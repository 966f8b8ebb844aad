"""drive-r1 models: InternViT vision encoder + pixel shuffle + projector + Qwen2 LM, tokenizer, chat template,
checkpoint load/save, and the prefix-shared KV-cache sampler."""

from .chat import encode_chat, encode_prompt
from .checkpoint import load_model, load_pretrained, save_pretrained
from .image import load_image
from .intern_vit import InternVisionModel, InternViTConfig
from .model import VLM, VLMConfig, VLMContext, VLMPrompt, pixel_shuffle, preset, splice_image_embeds
from .qwen2 import Qwen2Config, Qwen2ForCausalLM
from .sampler import Completions, SamplingParams
from .tokenizer import Tokenizer

__all__ = [
    "VLM", "VLMConfig", "VLMContext", "VLMPrompt", "Qwen2Config", "Qwen2ForCausalLM", "InternViTConfig",
    "InternVisionModel", "Tokenizer", "SamplingParams", "Completions", "encode_chat", "encode_prompt",
    "load_model", "load_pretrained", "save_pretrained", "load_image", "pixel_shuffle", "preset",
    "splice_image_embeds",
]
