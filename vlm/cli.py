"""`drive-r1 generate`: sample a completion from a checkpoint directory (drive-r1 VLM or an HF Qwen2 LM)."""

from __future__ import annotations

import argparse
import math
import os

import torch

from . import chat
from .checkpoint import load_pretrained
from .image import MAX_TILES, load_tiles, normalise
from .model import VLMPrompt
from .sampler import SamplingParams


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="drive-r1 generate", description=__doc__)
    p.add_argument("--model", required=True, help="checkpoint directory (config.json, model.safetensors, tokenizer.json)")
    p.add_argument("--prompt", required=True, help="user message; each <image> marks where an --image goes")
    p.add_argument("--system", default=None, help="optional system message")
    p.add_argument("--image", action="append", default=[], help="RGB image file (repeatable, in placeholder order)")
    p.add_argument("--max-tiles", type=int, default=0,
                   help="ViT tiles each --image may use (InternVL's chat max_num, e.g. 12); 0 = the model's own "
                        "rule: its max_tiles shared by the prompt's images, as in training")
    p.add_argument("--max-new-tokens", type=int, default=128, help="tokens to generate at most, >= 1 (default 128)")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--greedy", action="store_true", help="argmax decoding")
    mode.add_argument("--temperature", type=float, default=0.9,
                      help="sampling temperature, finite and > 0 (default 0.9)")
    p.add_argument("--top-p", type=float, default=1.0, help="nucleus sampling, in (0, 1]; 1 = off (default)")
    p.add_argument("--top-k", type=int, default=0, help="top-k sampling, >= 0; 0 = off (default)")
    p.add_argument("--stop", action="append", default=[], help="extra stop string (repeatable), e.g. </trajectory>")
    p.add_argument("--seed", type=int, default=0, help="sampling seed, in [0, 2**63 - 1] (default 0)")
    return p


SEED_MAX = 2**63 - 1  # torch.Generator.manual_seed takes a 64-bit integer


def check_args(args: argparse.Namespace) -> None:
    """The flag values that need no model, checked before it loads: a ValueError naming the flag."""
    if args.max_new_tokens < 1:
        raise ValueError(f"--max-new-tokens must be >= 1 (got {args.max_new_tokens})")
    if not 0 <= args.max_tiles <= MAX_TILES:
        raise ValueError(f"--max-tiles must be 0 (the model's rule) or a tile count from 1 to {MAX_TILES}, "
                         f"got {args.max_tiles}")
    if not (math.isfinite(args.temperature) and args.temperature > 0):
        raise ValueError(f"--temperature must be a finite number > 0 (got {args.temperature}); use --greedy for "
                         "argmax decoding")
    if not 0.0 < args.top_p <= 1.0:
        raise ValueError(f"--top-p must be in (0, 1] (got {args.top_p})")
    if args.top_k < 0:
        raise ValueError(f"--top-k must be >= 0, 0 = off (got {args.top_k})")
    if not 0 <= args.seed <= SEED_MAX:
        raise ValueError(f"--seed must be in [0, 2**63 - 1] (got {args.seed})")
    for f in args.image:  # a missing file is found when it is read, after the checks that need the model
        if os.path.isdir(f):
            raise ValueError(f"--image {f}: is a directory, not an image file")


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    check_args(args)
    model, tok = load_pretrained(args.model)
    model.eval()
    cfg = model.cfg
    prompt = args.prompt
    n_placeholders = prompt.count(chat.IMAGE_PLACEHOLDER)
    if args.image and n_placeholders == 0:
        prompt = f"{chat.IMAGE_PLACEHOLDER}\n" * len(args.image) + prompt  # InternVL puts the images first
        n_placeholders = len(args.image)
    if n_placeholders != len(args.image):
        raise ValueError(f"the prompt has {n_placeholders} {chat.IMAGE_PLACEHOLDER} placeholders but {len(args.image)} --image files were given")
    if args.image and cfg.vision is None:
        raise ValueError(f"{args.model}: text-only model, cannot take --image")
    pixels, image_tokens = None, []
    if args.image:  # each image as the model's ViT tiles (one unless its config sets max_tiles)
        budget = args.max_tiles or cfg.tiles_per_image(len(args.image))
        tiles = [load_tiles(f, cfg.vision.image_size, budget, cfg.use_thumbnail) for f in args.image]
        pixels = normalise(torch.cat(tiles))
        image_tokens = [cfg.image_tokens_per_image * len(t) for t in tiles]
    messages = ([{"role": "system", "content": args.system}] if args.system is not None else []) + [
        {"role": "user", "content": prompt}
    ]
    ids = chat.encode_prompt(tok, messages, image_tokens)
    context = cfg.lm.max_position_embeddings
    if len(ids) + args.max_new_tokens > context:
        raise ValueError(
            f"prompt of {len(ids)} tokens + --max-new-tokens {args.max_new_tokens} exceeds the model context of {context}"
        )
    stop_ids, stop_seqs = list(cfg.stop_token_ids), []
    for s in args.stop:
        enc = tok.encode(s)
        (stop_ids if len(enc) == 1 else stop_seqs).append(enc[0] if len(enc) == 1 else enc)
    params = SamplingParams(
        max_new_tokens=args.max_new_tokens,
        temperature=args.temperature,
        top_p=args.top_p,
        top_k=args.top_k,
        greedy=args.greedy,
        stop_token_ids=tuple(stop_ids),
    )
    gen = torch.Generator().manual_seed(args.seed)
    with torch.no_grad():
        ctx = model.prepare([VLMPrompt(ids, pixels)])
        out = model.generate(ctx, 1, params, gen, stop_sequences=stop_seqs)
    n = int(out.lengths[0])
    comp = out.ids[0, :n].tolist()
    if bool(out.finished[0]) and comp and comp[-1] in cfg.stop_token_ids:
        comp = comp[:-1]  # the end-of-turn token is not part of the text
    print(tok.decode(comp))
    return 0
