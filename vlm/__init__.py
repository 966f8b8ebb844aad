"""drive-r1 models: InternViT vision encoder + pixel shuffle + projector + a Qwen2, InternLM2 or Phi-3 LM (the LMs
of InternVL2-1B, 2B and 4B), tokenizer, chat templates, checkpoint load/save, and the prefix-shared KV-cache
sampler."""

from .chat import encode_chat, encode_prompt
from .checkpoint import load_model, load_pretrained, save_pretrained
from .image import load_image
from .intern_vit import InternVisionModel, InternViTConfig
from .internlm2 import InternLM2Config, InternLM2ForCausalLM
from .model import VLM, VLMConfig, VLMContext, VLMPrompt, pixel_shuffle, preset, splice_image_embeds
from .phi3 import Phi3Config, Phi3ForCausalLM
from .qwen2 import Qwen2Config, Qwen2ForCausalLM
from .sampler import Completions, SamplingParams
from .tokenizer import Tokenizer

__all__ = [
    "VLM", "VLMConfig", "VLMContext", "VLMPrompt", "Qwen2Config", "Qwen2ForCausalLM", "Phi3Config", "Phi3ForCausalLM",
    "InternLM2Config", "InternLM2ForCausalLM", "InternViTConfig",
    "InternVisionModel", "Tokenizer", "SamplingParams", "Completions", "encode_chat", "encode_prompt",
    "load_model", "load_pretrained", "save_pretrained", "load_image", "pixel_shuffle", "preset",
    "splice_image_embeds",
]
