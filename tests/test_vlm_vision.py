"""Vision side: InternViT against transformers' InternVLVisionModel, the pixel-shuffle channel order, position-
embedding interpolation, image-feature splicing and preprocessing."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from vlm import VLM, InternVisionModel, InternViTConfig, pixel_shuffle, preset, splice_image_embeds
from vlm.image import IMAGENET_MEAN, IMAGENET_STD, dynamic_preprocess, load_image
from vlm.intern_vit import interpolate_pos_embed


def test_pixel_shuffle_channel_order_on_hand_built_tensor():
    # x[0, r, c, ch] = 100 r + 10 c + ch on a 4x4 grid with 2 channels
    r, c, ch = torch.meshgrid(torch.arange(4), torch.arange(4), torch.arange(2), indexing="ij")
    x = (100 * r + 10 * c + ch)[None].float()
    out = pixel_shuffle(x)
    assert out.shape == (1, 2, 2, 8)
    # token (i, j) = [x(2i,2j), x(2i,2j+1), x(2i+1,2j), x(2i+1,2j+1)], channels innermost
    assert out[0, 0, 1].tolist() == [20, 21, 30, 31, 120, 121, 130, 131]
    assert out[0, 1, 0].tolist() == [200, 201, 210, 211, 300, 301, 310, 311]
    assert out[0, 1, 1].tolist() == [220, 221, 230, 231, 320, 321, 330, 331]


def test_pixel_shuffle_equals_internvl_view_permute():
    x = torch.randn(3, 8, 8, 5)
    n, w, h, c = x.shape  # InternVL's ps_version v2, written out as in its modeling file
    y = x.view(n, w, h // 2, c * 2).permute(0, 2, 1, 3).contiguous()
    y = y.view(n, h // 2, w // 2, c * 4).permute(0, 2, 1, 3).contiguous()
    assert torch.equal(pixel_shuffle(x), y)


def test_pos_embed_interpolation_is_identity_at_native_size():
    pos = torch.randn(1, 8 * 8, 16)
    assert torch.allclose(interpolate_pos_embed(pos, 8, 8, 8), pos, atol=1e-6)
    bigger = interpolate_pos_embed(pos, 8, 12, 12)
    assert bigger.shape == (1, 144, 16)
    assert not torch.allclose(bigger[:, :64], pos)


def _hf_vit(cfg: InternViTConfig):
    from transformers.models.internvl.configuration_internvl import InternVLVisionConfig
    from transformers.models.internvl.modeling_internvl import InternVLVisionModel

    hcfg = InternVLVisionConfig(
        hidden_size=cfg.hidden_size, num_hidden_layers=cfg.num_hidden_layers,
        num_attention_heads=cfg.num_attention_heads, intermediate_size=cfg.intermediate_size,
        image_size=[cfg.image_size] * 2, patch_size=[cfg.patch_size] * 2, attention_bias=True, use_qk_norm=False,
        norm_type="layer_norm", layer_norm_eps=cfg.layer_norm_eps, use_mean_pooling=True, hidden_act="gelu",
        layer_scale_init_value=0.5, use_absolute_position_embeddings=True,
    )
    torch.manual_seed(0)
    return InternVLVisionModel(hcfg).eval()


def _hf_to_ours(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """The key map of transformers' convert_internvl_weights_to_hf.py, run backwards (q/k/v fused into qkv)."""
    out = {
        "embeddings.class_embedding": sd["embeddings.cls_token"],
        "embeddings.position_embedding": sd["embeddings.position_embeddings"],
        "embeddings.patch_embedding.weight": sd["embeddings.patch_embeddings.projection.weight"],
        "embeddings.patch_embedding.bias": sd["embeddings.patch_embeddings.projection.bias"],
    }
    n = 1 + max(int(k.split(".")[2]) for k in sd if k.startswith("encoder.layer."))
    for i in range(n):
        h, o = f"encoder.layer.{i}.", f"encoder.layers.{i}."
        for part in ("weight", "bias"):
            out[o + f"attn.qkv.{part}"] = torch.cat([sd[h + f"attention.{x}_proj.{part}"] for x in "qkv"])
            out[o + f"attn.proj.{part}"] = sd[h + f"attention.projection_layer.{part}"]
            out[o + f"norm1.{part}"] = sd[h + f"layernorm_before.{part}"]
            out[o + f"norm2.{part}"] = sd[h + f"layernorm_after.{part}"]
            out[o + f"mlp.fc1.{part}"] = sd[h + f"mlp.fc1.{part}"]
            out[o + f"mlp.fc2.{part}"] = sd[h + f"mlp.fc2.{part}"]
        out[o + "ls1"], out[o + "ls2"] = sd[h + "lambda_1"], sd[h + "lambda_2"]
    return out


def test_intern_vit_matches_transformers():
    cfg = InternViTConfig(image_size=56, patch_size=14, hidden_size=32, num_hidden_layers=2, num_attention_heads=2,
                          intermediate_size=64)
    hf = _hf_vit(cfg)
    with torch.no_grad():  # HF starts these at zero; random values make the test see their placement
        hf.embeddings.cls_token.normal_()
        hf.embeddings.position_embeddings.normal_()
    ours = InternVisionModel(cfg).eval()
    ours.load_state_dict(_hf_to_ours(hf.state_dict()), strict=True)
    x = torch.randn(2, 3, 56, 56)
    with torch.no_grad():
        ref = hf(pixel_values=x).last_hidden_state
        got = ours(x)
        assert (got - ref).abs().max().item() < 1e-4
        big = torch.randn(1, 3, 112, 112)  # a 8x8 grid: position embedding interpolated from 4x4
        assert (ours(big) - hf(pixel_values=big).last_hidden_state).abs().max().item() < 1e-4


def test_image_token_count_mismatch_names_both_counts():
    embeds = torch.zeros(1, 6, 4)
    mask = torch.tensor([[False, True, True, True, False, False]])
    with pytest.raises(ValueError, match="3 image-context tokens but the images give 4 features"):
        splice_image_embeds(embeds, mask, torch.ones(4, 4))


def test_multi_image_features_are_spliced_in_order():
    cfg = preset("micro", vocab_size=64)
    cfg.img_context_token_id = 3
    model = VLM(cfg).init_weights().eval()
    n = cfg.image_tokens_per_image
    ids = torch.tensor([[1] + [3] * n + [2, 5] + [3] * n + [6]])
    pix = torch.randn(2, 3, 56, 56)
    with torch.no_grad():
        emb = model.embed(ids, torch.ones_like(ids, dtype=torch.bool), model.vit_features(pix))
        feats = model.mlp1(model.vit_features(pix))  # [2, n, H]
    assert torch.equal(emb[0, 1 : 1 + n], feats[0])
    assert torch.equal(emb[0, 3 + n : 3 + 2 * n], feats[1])
    assert torch.equal(emb[0, 0], model.language_model.model.embed_tokens.weight[1])
    with pytest.raises(ValueError, match=f"{2 * n} image-context tokens but the images give {n} features"):
        model(ids, pixel_values=pix[:1])


def test_load_image_normalises_and_resizes(tmp_path):
    img = Image.new("RGB", (30, 20), (255, 128, 0))
    img.save(tmp_path / "a.png")
    x = load_image(tmp_path / "a.png", 28)
    assert x.shape == (3, 28, 28)
    expect = [(255 / 255 - IMAGENET_MEAN[0]) / IMAGENET_STD[0], (128 / 255 - IMAGENET_MEAN[1]) / IMAGENET_STD[1],
              (0 - IMAGENET_MEAN[2]) / IMAGENET_STD[2]]
    assert torch.allclose(x[:, 5, 5], torch.tensor(expect), atol=1e-5)
    with pytest.raises(FileNotFoundError, match="no such image file"):
        load_image(tmp_path / "missing.png", 28)


def test_dynamic_preprocess_tiles():
    tiles = dynamic_preprocess(Image.new("RGB", (896, 448)), image_size=448)
    assert len(tiles) == 3 and all(t.size == (448, 448) for t in tiles)  # 2x1 grid + thumbnail
    assert len(dynamic_preprocess(Image.new("RGB", (448, 448)), image_size=448)) == 1


def test_image_store_keeps_uint8_within_its_budget_and_gives_the_same_input(tmp_path):
    from data.schema import PlanningSample
    from drive_r1.recipes.common import ImageStore

    rng = np.random.default_rng(0)
    for k in range(5):
        Image.fromarray(rng.integers(0, 256, (40, 50, 3), dtype=np.uint8)).save(tmp_path / f"{k}.png")

    def sample(*ks):
        return PlanningSample(id="s", scene="s", images=[{"camera": f"C{k}", "path": f"{k}.png"} for k in ks],
                              ego_history=[], ego_status={}, command="FORWARD", future=[], future_mask=[],
                              meta_action={}, root=str(tmp_path))

    def reference(k):  # the float input as vlm.image computed it before the cache kept uint8 (numpy, then torch)
        with Image.open(tmp_path / f"{k}.png") as im:
            x = np.asarray(im.convert("RGB").resize((28, 28), Image.BICUBIC), dtype=np.float32) / 255.0
        x = torch.from_numpy(x).permute(2, 0, 1)
        return (x - torch.tensor(IMAGENET_MEAN).view(3, 1, 1)) / torch.tensor(IMAGENET_STD).view(3, 1, 1)

    one = 3 * 28 * 28  # bytes of one cached image
    store = ImageStore(28, max_bytes=2 * one)
    for ks in [(0, 1), (2,), (0, 3), (4, 4), (1, 2)]:
        x = store.pixels(sample(*ks))
        assert torch.equal(x, torch.stack([reference(k) for k in ks]))  # bit-equal, evicted and read again or not
        assert store.bytes <= 2 * one and store.bytes == sum(t.numel() for t in store._cache.values())
    assert list(store._cache) == [(tmp_path / "1.png", 1), (tmp_path / "2.png", 1)]  # the two most recently used
    assert all(t.dtype == torch.uint8 for t in store._cache.values())


def test_prompts_hold_token_ids_and_load_their_images_when_a_batch_needs_them(tmp_path):
    """A dataset's prompts keep no pixels (a nuScenes run would hold every image as float32 at once); `prepare`
    loads each batch's through the store, blank images as zeros and "drop" prompts without any."""
    from data.schema import read_samples
    from drive_r1.cli import main as cli
    from drive_r1.recipes.common import ImageStore, ModelSection, build_or_load, plan_prompt, tokenizer_corpus

    assert cli(["data", "synth", "--out", str(tmp_path), "--train", "4", "--val", "1", "--image-size", "56",
                "--no-progress"]) == 0
    samples = read_samples(tmp_path / "train.jsonl")
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=400), tokenizer_corpus(samples))
    store = ImageStore(56)
    prompts = {m: [plan_prompt(s, tok, model, store, cot=True, image_mode=m) for s in samples]
               for m in ("real", "blank", "drop")}
    assert all(p.pixel_values is None for ps in prompts.values() for p in ps) and store.bytes == 0
    ctx = model.prepare(prompts["real"])
    for s, got in zip(samples, ctx.pixel_values):
        assert torch.equal(got, torch.stack([load_image(p, 56) for p in s.image_paths()]))
    assert store.bytes == 4 * 2 * 3 * 56 * 56  # 4 samples, 2 cameras, uint8
    blank = model.prepare(prompts["blank"]).pixel_values
    assert all(x.shape == (2, 3, 56, 56) and not x.any() for x in blank)
    assert model.prepare(prompts["drop"]).pixel_values == [None] * 4
    assert len(prompts["drop"][0].input_ids) < len(prompts["real"][0].input_ids)  # no image tokens either


def test_tiny_deep_is_tiny_with_twice_the_lm_layers():
    tiny, deep = preset("tiny"), preset("tiny-deep")
    assert (tiny.lm.num_hidden_layers, deep.lm.num_hidden_layers) == (4, 8)
    assert {**deep.lm.to_dict(), "num_hidden_layers": 4} == tiny.lm.to_dict()
    assert deep.vision.to_dict() == tiny.vision.to_dict()
    with pytest.raises(ValueError, match="unknown preset 'tiny-wide'; choose 'micro', 'tiny', 'tiny-deep' or 'small'"):
        preset("tiny-wide")
