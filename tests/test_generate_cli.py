"""`drive-r1 generate` end to end in a subprocess: same text as transformers on an HF Qwen2 directory, images on a
drive-r1 checkpoint, and one-line errors with exit code 2 on bad input."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from PIL import Image
from vlm_testlib import hf_qwen2_dir, tiny_tokenizer

from drive_r1 import cli
from vlm import VLM, VLMPrompt, encode_prompt, load_image, load_pretrained, preset, save_pretrained
from vlm.sampler import SamplingParams


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "drive_r1.cli", "generate", *args], capture_output=True, text=True,
                          timeout=120)


@pytest.fixture(scope="module")
def hf_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("hf_cli")
    hf, tok = hf_qwen2_dir(d, seed=2)
    return d, hf, tok


def test_greedy_cli_prints_hf_generate_text(hf_dir):
    d, hf, tok = hf_dir
    prompt = "the ego car keeps speed and turns left"
    ids = torch.tensor([encode_prompt(tok, [{"role": "user", "content": prompt}])])
    stops = [tok.end_of_turn_id, tok.pad_id]
    with torch.no_grad():
        ref = hf.generate(input_ids=ids, max_new_tokens=32, do_sample=False, eos_token_id=stops,
                          pad_token_id=tok.pad_id)[0, ids.shape[1]:].tolist()
    if ref and ref[-1] in stops:
        ref = ref[:-1]
    assert len(ref) > 5
    res = _run("--model", str(d), "--prompt", prompt, "--greedy", "--max-new-tokens", "32")
    assert res.returncode == 0, res.stderr
    assert res.stdout == tok.decode(ref) + "\n"


def _greedy(model: VLM, ids: list[int], pix: torch.Tensor) -> list[int]:
    """12 greedy tokens from the model itself, the end-of-turn token dropped: the reference for the CLI."""
    out = model.generate(model.prepare([VLMPrompt(ids, pix)]), 1,
                         SamplingParams(max_new_tokens=12, greedy=True, stop_token_ids=model.cfg.stop_token_ids))
    comp = out.ids[0, : out.lengths[0]].tolist()
    return comp[:-1] if out.finished[0] else comp


def _assert_cli_writes(text: str, tmp_path, prompt: str, *extra: str) -> None:
    res = _run("--model", str(tmp_path / "ckpt"), "--prompt", prompt, "--image", str(tmp_path / "cam.png"),
               "--greedy", "--max-new-tokens", "12", *extra)
    assert res.returncode == 0, res.stderr
    assert res.stdout == text + "\n"


def test_vlm_checkpoint_with_image_round_trips(tmp_path):
    tok = tiny_tokenizer()
    cfg = preset("micro", vocab_size=tok.vocab_size)
    cfg.img_context_token_id, cfg.pad_token_id = tok.img_context_id, tok.pad_id
    cfg.stop_token_ids = (tok.end_of_turn_id,)
    torch.manual_seed(0)
    model = VLM(cfg).init_weights(std=0.1).eval()
    save_pretrained(model, tok, tmp_path / "ckpt")
    save_pretrained(model, tok, tmp_path / "ckpt")  # overwriting an existing checkpoint works
    assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no temp dirs left behind
    assert json.loads((tmp_path / "ckpt" / "config.json").read_text())["architecture"] == "DriveR1VLM"
    loaded, _ = load_pretrained(tmp_path / "ckpt")
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    Image.new("RGB", (64, 48), (10, 200, 30)).save(tmp_path / "cam.png")
    prompt = "CAM_FRONT: <image>\nMission Goal: LEFT"
    ids = encode_prompt(tok, [{"role": "user", "content": prompt}], cfg.image_tokens_per_image)
    pix = load_image(tmp_path / "cam.png", cfg.vision.image_size)[None]
    comp = _greedy(model, ids, pix)
    _assert_cli_writes(tok.decode(comp), tmp_path, prompt)


def test_a_tiled_checkpoint_generates_from_its_tiles(tmp_path):
    """A checkpoint saved with max_tiles = 6 reads a 16:9 --image as InternVL does: a 2x1 grid and the thumbnail,
    three tiles' image tokens in the prompt (reference: the tiles made here with dynamic_preprocess)."""
    from vlm.image import dynamic_preprocess, to_tensor

    tok = tiny_tokenizer()
    cfg = preset("micro", vocab_size=tok.vocab_size)
    cfg.img_context_token_id, cfg.pad_token_id = tok.img_context_id, tok.pad_id
    cfg.stop_token_ids, cfg.max_tiles = (tok.end_of_turn_id,), 6
    torch.manual_seed(1)
    model = VLM(cfg).init_weights(std=0.1).eval()
    save_pretrained(model, tok, tmp_path / "ckpt")
    Image.effect_mandelbrot((112, 63), (-2, -1, 1, 1), 50).convert("RGB").save(tmp_path / "cam.png")
    prompt = "CAM_FRONT: <image>\nMission Goal: LEFT"
    tiles = dynamic_preprocess(Image.open(tmp_path / "cam.png").convert("RGB"), max_num=6, image_size=56)
    assert len(tiles) == 3
    ids = encode_prompt(tok, [{"role": "user", "content": prompt}], [3 * cfg.image_tokens_per_image])
    pix = torch.stack([to_tensor(t, 56) for t in tiles])
    comp = _greedy(model, ids, pix)
    _assert_cli_writes(tok.decode(comp), tmp_path, prompt)
    thumb_only = encode_prompt(tok, [{"role": "user", "content": prompt}], cfg.image_tokens_per_image)
    assert _greedy(model, thumb_only, pix[2:]) != comp  # the tiles matter
    # --max-tiles 1 overrides the model's rule: one tile, the image resized (InternVL chat's max_num per image)
    one = torch.stack([to_tensor(Image.open(tmp_path / "cam.png").convert("RGB"), 56)])
    _assert_cli_writes(tok.decode(_greedy(model, thumb_only, one)), tmp_path, prompt, "--max-tiles", "1")


def test_bad_input_gives_one_line_and_exit_2(hf_dir, tmp_path, capsys):
    d, _, _ = hf_dir
    bad_arch = tmp_path / "bad_arch"
    bad_arch.mkdir()
    (bad_arch / "config.json").write_text(json.dumps({"architectures": ["GPT2LMHeadModel"]}))
    missing = tmp_path / "missing_tensors"
    missing.mkdir()
    from safetensors.torch import load_file, save_file

    state = load_file(str(d / "model.safetensors"))
    del state["model.norm.weight"]
    save_file(state, str(missing / "model.safetensors"))
    for f in ("config.json", "tokenizer.json"):
        (missing / f).write_text((d / f).read_text())
    cases = [
        (["--model", str(tmp_path / "nope"), "--prompt", "x"], "no such checkpoint directory"),
        (["--model", str(bad_arch), "--prompt", "x"], "unknown architecture 'GPT2LMHeadModel'"),
        (["--model", str(missing), "--prompt", "x"], "missing tensors: language_model.model.norm.weight"),
        (["--model", str(d), "--prompt", "stop " * 200, "--max-new-tokens", "8"], "exceeds the model context of 256"),
        (["--model", str(d), "--prompt", "x", "--image", str(tmp_path / "a.png")], "text-only model, cannot take --image"),
    ]
    for i, (argv, needle) in enumerate(cases):
        if i < 2:  # the real console path, in a subprocess
            rc, stderr = (res := _run(*argv)).returncode, res.stderr
        else:  # the same dispatcher in-process, to keep the test fast
            rc = cli.main(["generate", *argv])
            stderr = capsys.readouterr().err
        assert rc == 2, (argv, stderr)
        lines = stderr.strip().splitlines()
        assert len(lines) == 1 and needle in lines[0], (needle, stderr)


@pytest.mark.parametrize("fail_at", [1, 2, 3])  # the rename aside, the rename into place, the deletion of the old
def test_a_failed_save_leaves_the_old_checkpoint_and_no_stray_directory(tmp_path, monkeypatch, capsys, fail_at):
    import os
    import shutil

    import vlm.checkpoint as ckpt

    tok = tiny_tokenizer()
    cfg = preset("micro", vocab_size=tok.vocab_size)
    cfg.img_context_token_id, cfg.pad_token_id = tok.img_context_id, tok.pad_id
    torch.manual_seed(0)
    save_pretrained(VLM(cfg).init_weights(std=0.1), tok, tmp_path / "ckpt")
    before = (tmp_path / "ckpt" / "model.safetensors").read_bytes()
    calls, real_replace, real_rmtree = [], os.replace, shutil.rmtree

    def replace(src, dst):  # counts the directory renames only (files are written by their own atomic renames)
        if os.path.isdir(src):
            calls.append((src, dst))
        if fail_at < 3 and os.path.isdir(src) and len(calls) == fail_at:
            raise PermissionError(13, "Permission denied", str(src))
        real_replace(src, dst)

    def rmtree(path, ignore_errors=False):
        if fail_at == 3 and ".old-" in str(path):
            return  # as a read-only old directory: nothing removed, errors ignored
        real_rmtree(path, ignore_errors=ignore_errors)

    monkeypatch.setattr(ckpt.os, "replace", replace)
    monkeypatch.setattr(ckpt.shutil, "rmtree", rmtree)
    torch.manual_seed(1)
    other = VLM(cfg).init_weights(std=0.1)
    if fail_at < 3:
        with pytest.raises(PermissionError):
            save_pretrained(other, tok, tmp_path / "ckpt")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["ckpt"]  # no .tmp- or .old- directory left
        assert (tmp_path / "ckpt" / "model.safetensors").read_bytes() == before
    else:
        save_pretrained(other, tok, tmp_path / "ckpt")
        left = sorted(p.name for p in tmp_path.iterdir())
        assert left[0] == "ckpt" and len(left) == 2 and left[1].startswith("ckpt.old-")
        assert (tmp_path / "ckpt" / "model.safetensors").read_bytes() != before
        assert f"the previous checkpoint could not be deleted and is left at {tmp_path / left[1]}" in \
            capsys.readouterr().err
