"""InternVL's dynamic tiling in the recipes (`model.max_tiles`, `VLMConfig.max_tiles`): the grid each image gets,
the tiles' pixels, the prompt's image tokens, a training step and an eval on tiled images, and the setting's way
through config.json (this project's and a released InternVL2 directory's)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from PIL import Image

from data.schema import PlanningSample
from drive_r1.config import ConfigError
from drive_r1.recipes.common import ImageStore, ModelSection, build_or_load, plan_prompt, tokenizer_corpus
from vlm import load_pretrained, save_pretrained
from vlm.checkpoint import read_config
from vlm.image import IMAGENET_MEAN, IMAGENET_STD, dynamic_preprocess, tile_count, tile_grid


@pytest.mark.parametrize("w, h, max_num, grid, tiles", [
    (1600, 900, 6, (2, 1), 3),  # nuScenes' cameras, InternVL2's fine-tune budget: 2:1 is nearer 16:9 than 3:2
    (1600, 900, 12, (4, 2), 9),  # the released configs' 12: ties with 2:1, and 1600x900 > half of 8 tiles' area
    (900, 1600, 6, (1, 2), 3),
    (896, 448, 12, (2, 1), 3),  # ties with (4, 2) too, but 896x448 is not more than half of 8 tiles' 448^2
    (1792, 896, 12, (4, 2), 9),  # ... and this is (1.6e6 > 0.8e6)
    (448, 448, 12, (1, 1), 1),  # one tile: no thumbnail
    (1600, 900, 3, (2, 1), 3),  # two cameras sharing 6
    (1600, 900, 1, (1, 1), 1),  # six cameras sharing 6
    (64, 36, 6, (2, 1), 3),  # the fixture's images at the micro ViT's 56 px
])
def test_tile_grid_picks_internvls_grid(w, h, max_num, grid, tiles):
    """Hand-worked cases of InternVL's rule: the grid of at most max_num tiles nearest the image's aspect ratio,
    a tie going to the later (larger) grid only when the image's area exceeds half of that grid's."""
    assert tile_grid(w, h, max_num, 448 if w > 100 else 56) == grid
    assert tile_count(w, h, max_num, 448 if w > 100 else 56) == tiles
    assert tile_count(w, h, max_num, 448 if w > 100 else 56, use_thumbnail=False) == grid[0] * grid[1]


def write_images(root, sizes):
    rng = np.random.default_rng(0)
    for k, (w, h) in enumerate(sizes):
        Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(root / f"{k}.png")


def sample(root, *ks):
    return PlanningSample(id="s", scene="s", images=[{"camera": f"C{k}", "path": f"{k}.png"} for k in ks],
                          ego_history=[[0.0, 0.0]] * 4, ego_status={"speed": 1.0}, command="FORWARD",
                          future=[[0.0, 1.0]] * 6, future_mask=[1] * 6, meta_action={}, root=str(root))


def normalised(img: Image.Image) -> torch.Tensor:
    x = torch.from_numpy(np.asarray(img.convert("RGB"), dtype=np.float32) / 255.0).permute(2, 0, 1)
    return (x - torch.tensor(IMAGENET_MEAN).view(3, 1, 1)) / torch.tensor(IMAGENET_STD).view(3, 1, 1)


def test_the_store_gives_each_image_its_tiles_in_internvls_order(tmp_path):
    """Each camera's tiles as InternVL's transform makes them (the grid's crops of the bicubic resize, row-major,
    then the thumbnail), cameras in order; the budget is split between a sample's cameras; blank images keep the
    tile count, so a prompt's form does not change."""
    write_images(tmp_path, [(168, 112), (63, 112), (56, 56)])  # 3:2, portrait 9:16, square
    store = ImageStore(56, max_tiles=6)
    s = sample(tmp_path, 0, 1, 2)  # three cameras: 6 // 3 = 2 tiles each before the thumbnail
    assert store.tile_counts(s) == [3, 3, 1]  # 3:2 within 2 tiles: 2x1 (ties 1x1, larger than half of 2 tiles)
    assert store.image_tokens(s, 4) == [12, 12, 4]
    with Image.open(tmp_path / "0.png") as im:
        rgb = im.convert("RGB")
        wide = rgb.resize((112, 56), Image.BICUBIC)
        tiles0 = [wide.crop((0, 0, 56, 56)), wide.crop((56, 0, 112, 56)), rgb.resize((56, 56), Image.BICUBIC)]
        alone0 = dynamic_preprocess(rgb, max_num=6, image_size=56)
    with Image.open(tmp_path / "1.png") as im:
        tall = im.convert("RGB").resize((56, 112), Image.BICUBIC)
        tiles1 = [tall.crop((0, 0, 56, 56)), tall.crop((0, 56, 56, 112)), im.convert("RGB").resize((56, 56), Image.BICUBIC)]
    with Image.open(tmp_path / "2.png") as im:
        tiles2 = [im.convert("RGB")]
    x = store.pixels(s)
    ref = torch.stack([normalised(t) for t in [*tiles0, *tiles1, *tiles2]])
    assert x.shape == (7, 3, 56, 56) and torch.allclose(x, ref, atol=1e-6)
    one = store.pixels(sample(tmp_path, 0))  # alone, the 3:2 image has all 6: a 3x2 grid and the thumbnail
    assert len(alone0) == 7 and store.tile_counts(sample(tmp_path, 0)) == [7]
    assert torch.allclose(one, torch.stack([normalised(t) for t in alone0]), atol=1e-6)
    blank = store.pixels(s, "blank")
    assert blank.shape == x.shape and not blank.any()
    assert store.pixels(s, "drop") is None
    untiled = ImageStore(56)
    assert untiled.tile_counts(s) == [1, 1, 1] and untiled.pixels(s).shape == (3, 3, 56, 56)


def test_a_missing_or_broken_image_names_its_file_when_the_prompt_is_built(tmp_path):
    write_images(tmp_path, [(112, 63)])
    (tmp_path / "1.png").write_bytes(b"not a png")
    store = ImageStore(56, max_tiles=6)
    with pytest.raises(ValueError, match=r"1\.png: cannot read image"):
        store.tile_counts(sample(tmp_path, 0, 1))
    with pytest.raises(FileNotFoundError, match=r"7\.png: no such image file"):
        store.tile_counts(sample(tmp_path, 7))


def test_a_tiled_prompt_trains_and_plans(tmp_path):
    """A micro model with model.max_tiles = 4 and two 16:9 cameras: each camera is 2 tiles + a thumbnail, the
    prompt carries that many image tokens, and the model's input is exactly the store's tiles. A training step
    (through the recipes' SFT) and greedy planning run on it, and the setting survives save and load."""
    from data.schema import read_samples
    from data.text import format_target
    from drive_r1.cli import main as cli
    from drive_r1.recipes.common import completion_ids
    from grpo_core.config import SFTConfig
    from grpo_core.sft import sft_train

    assert cli(["data", "synth", "--out", str(tmp_path), "--train", "3", "--val", "1", "--image-size", "56",
                "--no-progress"]) == 0
    samples = read_samples(tmp_path / "train.jsonl")
    for s in samples:  # the world's square images, made 16:9
        for p in s.image_paths():
            Image.open(p).convert("RGB").resize((112, 63)).save(p)
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=400, max_tiles=4), tokenizer_corpus(samples))
    assert model.cfg.max_tiles == 4
    store = ImageStore.for_model(model)
    prompts = [plan_prompt(s, tok, model, store, cot=False) for s in samples]
    per_tile = model.cfg.image_tokens_per_image
    assert all(p.input_ids.count(model.cfg.img_context_token_id) == 2 * 3 * per_tile for p in prompts)
    ctx = model.prepare(prompts)
    assert all(torch.equal(x, store.pixels(s)) and x.shape[0] == 6 for x, s in zip(ctx.pixel_values, samples))
    blank = [plan_prompt(s, tok, model, store, cot=False, image_mode="blank") for s in samples]
    assert blank[0].input_ids == prompts[0].input_ids  # the same form, only the pixels gone

    examples = [(p, completion_ids(tok, format_target(s, "none"))) for p, s in zip(prompts, samples)]
    (row,) = sft_train(model, examples, SFTConfig(steps=1, batch_size=3, micro_batch_size=3, lr=1e-3,
                                                  warmup_steps=0, progress=False), pad_id=tok.pad_id)
    assert np.isfinite(row["train/loss"])
    save_pretrained(model, tok, tmp_path / "m")
    loaded, _ = load_pretrained(tmp_path / "m")
    assert (loaded.cfg.max_tiles, loaded.cfg.use_thumbnail) == (4, True)
    assert json.loads((tmp_path / "m" / "config.json").read_text())["max_tiles"] == 4

    out = tmp_path / "eval"
    assert cli(["eval", "--model", str(tmp_path / "m"), "--data", str(tmp_path / "train.jsonl"), "--out", str(out),
                "--both", "--max-new-tokens", "8"]) == 0  # the eval reads the saved tiling and runs
    assert sorted(p.name for p in out.glob("predictions*.jsonl")) == ["predictions_image.jsonl", "predictions_no_image.jsonl"]


def test_the_released_configs_tiling_is_read(tmp_path):
    """A released InternVL2 config.json says dynamic_image_size / max_dynamic_patch / use_thumbnail; absent, they
    are InternVLChatConfig's defaults (no tiling). min_dynamic_patch other than 1 is refused by name."""
    base = {"architectures": ["InternVLChatModel"], "template": "Hermes-2", "vision_config": {},
            "llm_config": {"architectures": ["Qwen2ForCausalLM"], "vocab_size": 64, "hidden_size": 32,
                           "intermediate_size": 64, "num_hidden_layers": 1, "num_attention_heads": 2,
                           "num_key_value_heads": 1}}
    cases = [({}, (1, False)), ({"dynamic_image_size": True}, (6, False)),
             ({"dynamic_image_size": True, "max_dynamic_patch": 12, "use_thumbnail": True}, (12, True)),
             ({"dynamic_image_size": False, "max_dynamic_patch": 12}, (1, False))]
    for extra, want in cases:
        (tmp_path / "config.json").write_text(json.dumps({**base, **extra}))
        cfg, _ = read_config(tmp_path / "config.json")
        assert (cfg.max_tiles, cfg.use_thumbnail) == want, extra
    (tmp_path / "config.json").write_text(json.dumps({**base, "dynamic_image_size": True, "min_dynamic_patch": 2}))
    with pytest.raises(ValueError, match="min_dynamic_patch 2 is not supported"):
        read_config(tmp_path / "config.json")


def test_bad_max_tiles_is_a_config_error_naming_the_key(tmp_path):
    with pytest.raises(ConfigError, match="'model.max_tiles': 41"):
        build_or_load(ModelSection(preset="micro", vocab_size=300, max_tiles=41), ["a b c"] * 10)
    with pytest.raises(ConfigError, match="'model.max_tiles': -1"):
        build_or_load(ModelSection(preset="micro", vocab_size=300, max_tiles=-1), ["a b c"] * 10)
