"""SFT step time with the next batch's images read on a background thread (`ImageStore.prefetch`, the default)
against reading them in the step, on camera-sized JPEG files.

Each example is a planning-shaped prompt with one 1600x900 JPEG (nuScenes' camera size, written here: a smooth
scene with noise, quality 90), read and resized to the `tiny` preset's 112 px ViT input (`--tiles N`: InternVL's
tiling into at most N tiles, as `model.max_tiles`). The store's byte budget holds no more than a batch, so every
step reads its images from disk, as in a first epoch or on a dataset larger than the cache. The two settings take
turns, run by run, on the same model, examples and step order (`grpo_core.sft.sft_train`); medians of its own
`perf/step_s` and their ratio are reported, and the last line is JSON.

    python -m bench.prefetch [--steps 10] [--threads 1] [--batch 8] [--tiles 1] [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import tempfile
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from data.schema import PlanningSample
from drive_r1.recipes.common import DrivePrompt, ImageStore
from grpo_core.config import SFTConfig
from grpo_core.sft import sft_train
from vlm import VLM, preset

IMG_ID, PAD_ID = 3, 0
PROMPT, COMPLETION = 228, 58  # the demo's no-CoT probe: mean prompt and completion tokens


def write_jpegs(root: Path, n: int) -> list[Path]:
    rng = np.random.default_rng(0)
    y, x = np.mgrid[0:900, 0:1600]
    paths = []
    for k in range(n):
        base = np.stack([(x * (k + 1)) % 256, (y * 2 + 40 * k) % 256, ((x + y) // 3) % 256], axis=-1)
        img = np.clip(base + rng.normal(0, 5, base.shape), 0, 255).astype(np.uint8)
        paths.append(root / f"cam{k}.jpg")
        Image.fromarray(img).save(paths[-1], quality=90)
    return paths


class NoPrefetch(ImageStore):
    def prefetch(self, sample: PlanningSample) -> None:  # the step reads its own images
        return None


def examples_for(model: VLM, root: Path, n: int, store: ImageStore) -> list[tuple]:
    g = torch.Generator().manual_seed(1)
    vocab = model.cfg.lm.vocab_size
    out = []
    for k in range(n):
        s = PlanningSample(id=str(k), scene="s", images=[{"camera": "CAM_FRONT", "path": f"cam{k}.jpg"}],
                           ego_history=[], ego_status={}, command="FORWARD", future=[], future_mask=[],
                           meta_action={}, root=str(root))
        n_img = sum(store.image_tokens(s, model.cfg.image_tokens_per_image))
        text = torch.randint(16, vocab, (PROMPT - n_img,), generator=g).tolist()
        out.append((DrivePrompt([*([IMG_ID] * n_img), *text], None, s, store),
                    torch.randint(16, vocab, (COMPLETION,), generator=g).tolist()))
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=10, help="steps per run (the first is not counted)")
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads (the loader is one more)")
    ap.add_argument("--batch", type=int, default=8, help="examples per step, one image each")
    ap.add_argument("--tiles", type=int, default=1, help="model.max_tiles: 1 = one tile an image")
    ap.add_argument("--rounds", type=int, default=2, help="runs of each setting, taking turns")
    args = ap.parse_args(argv)
    if args.steps < 2 or args.batch < 1 or args.tiles < 1 or args.rounds < 1:
        raise SystemExit("bench.prefetch: need --steps >= 2 and --batch, --tiles, --rounds >= 1")
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = preset("tiny")
    cfg.img_context_token_id, cfg.pad_token_id, cfg.max_tiles = IMG_ID, PAD_ID, args.tiles
    model = VLM(cfg).init_weights()
    model.vision_model.requires_grad_(False)  # the recipes' frozen ViT
    n = args.batch * args.steps
    times: dict[str, list[float]] = {"prefetch": [], "in the step": []}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        paths = write_jpegs(root, n)
        kb = statistics.mean(p.stat().st_size for p in paths) / 1024
        for _ in range(args.rounds):
            for name, cls in (("prefetch", ImageStore), ("in the step", NoPrefetch)):
                store = cls.for_model(model)
                store.max_bytes = 3 * 112 * 112 * args.batch * (args.tiles + 1)  # about a batch: every step reads
                examples = examples_for(model, root, n, store)
                train = SFTConfig(steps=args.steps, batch_size=args.batch, micro_batch_size=args.batch, lr=1e-5,
                                  warmup_steps=0, progress=False, seed=0)
                rows = sft_train(model, examples, train, pad_id=PAD_ID)
                times[name] += [r["perf/step_s"] for r in rows[1:]]
    pre, step = statistics.median(times["prefetch"]), statistics.median(times["in the step"])
    print(f"# sft step, tiny preset, batch {args.batch}, one 1600x900 JPEG ({kb:.0f} KB) an example, "
          f"max_tiles {args.tiles}, {args.threads} torch thread(s), {platform.processor() or platform.machine()}, "
          f"torch {torch.__version__}")
    print("| images read | median step (s) |")
    print("|---|---|")
    print(f"| in the step | {step:.3f} |")
    print(f"| ahead, by the loader thread | {pre:.3f} |")
    print(f"speedup {step / pre:.2f}x over {len(times['prefetch'])} steps each")
    print(json.dumps({"bench": "prefetch", "threads": args.threads, "batch": args.batch, "tiles": args.tiles,
                      "prefetch_s": pre, "in_step_s": step, "speedup": step / pre}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
