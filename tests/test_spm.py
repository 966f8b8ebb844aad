"""A sentencepiece `tokenizer.model` (InternLM2's, so InternVL2-2B's) converted without the sentencepiece library
(`vlm.spm`), against the sentencepiece library itself: models trained here with InternLM2-like and Llama-like
settings must encode every line of this repository's docs to the same ids and decode them back alike."""

from __future__ import annotations

from pathlib import Path

import pytest
import sentencepiece as spm  # the reference: test extra only, never imported by the product
from vlm_testlib import INTERNLM2_LIKE
from vlm_testlib import train_spm as _train_spm

from vlm import load_pretrained, save_pretrained
from vlm.spm import read_model, spm_to_tokenizer
from vlm.tokenizer import SPECIAL_TOKENS

ROOT = Path(__file__).resolve().parents[1]
LINES = [ln.rstrip("\n") for f in ("README.md", "docs/EXPERIMENTS.md", "grpo_core/README.md")
         for ln in (ROOT / f).read_text().splitlines() if ln.strip()]
EDGE = ["hello  world", "  two leading spaces", "trailing  ", "emoji \U0001f697, é and 中文", "a\tb\nc", "12345.678",
        "<|im_start|>user\nhi<|im_end|>", "", " ", "   ", "Meta-action: straight, decelerate.", "  a  b   c  ",
        "\t x  \n  y ", " \u3000 z"]
LLAMA_LIKE = dict(byte_fallback=True, add_dummy_prefix=True, remove_extra_whitespaces=False,
                  normalization_rule_name="identity")


def train_spm(path: Path, vocab_size: int = 2000, **kw) -> spm.SentencePieceProcessor:
    return _train_spm(path, LINES, vocab_size, **kw)


@pytest.mark.parametrize("settings", [INTERNLM2_LIKE, LLAMA_LIKE,
                                      {**LLAMA_LIKE, "byte_fallback": False, "split_by_whitespace": False},
                                      {**LLAMA_LIKE, "remove_extra_whitespaces": True},
                                      {**INTERNLM2_LIKE, "remove_extra_whitespaces": True}],
                         ids=["internlm2-like", "llama-like", "no-byte-fallback", "llama-like-folding-spaces",
                              "internlm2-like-folding-spaces"])
def test_converted_tokenizer_encodes_like_sentencepiece(tmp_path, settings):
    sp = train_spm(tmp_path / "tokenizer.model", **settings)
    tok = spm_to_tokenizer(tmp_path / "tokenizer.model")
    assert tok.get_vocab_size() == sp.get_piece_size()
    texts = LINES + EDGE
    mismatched = [t for t in texts if tok.encode(t, add_special_tokens=False).ids != sp.encode(t)]
    assert not mismatched, mismatched[:3]
    if settings["byte_fallback"]:  # without it an unknown character decodes as <unk> where sentencepiece writes ⁇
        assert all(tok.decode(sp.encode(t)) == sp.decode(sp.encode(t)) for t in texts)
    multi = sum(len(sp.encode(t)) < len(t) for t in LINES)  # the merges are used: most lines take fewer pieces
    assert multi > 0.9 * len(LINES)


def test_the_model_file_is_read_as_sentencepiece_reads_it(tmp_path):
    sp = train_spm(tmp_path / "tokenizer.model", **INTERNLM2_LIKE)
    info = read_model(tmp_path / "tokenizer.model")
    assert [p for p, _, _ in info["pieces"]] == [sp.id_to_piece(i) for i in range(sp.get_piece_size())]
    assert all(abs(s - sp.get_score(i)) < 1e-6 for i, (_, s, _) in enumerate(info["pieces"]))
    kinds = [k for _, _, k in info["pieces"]]
    assert [i for i, k in enumerate(kinds) if k == 6] == [i for i in range(sp.get_piece_size()) if sp.is_byte(i)]
    assert [i for i, k in enumerate(kinds) if k == 3] == [i for i in range(sp.get_piece_size()) if sp.is_control(i)]
    assert info["byte_fallback"] and not info["add_dummy_prefix"] and info["model_type"] == 2
    assert info["unk_id"] == sp.unk_id()


def test_added_tokens_rename_pieces_or_follow_the_vocabulary(tmp_path):
    sp = train_spm(tmp_path / "tokenizer.model", **INTERNLM2_LIKE)
    n = sp.get_piece_size()
    added = {1: ("<s>", True), n: ("<img>", True), n + 1: ("<IMG_CONTEXT>", True)}
    tok = spm_to_tokenizer(tmp_path / "tokenizer.model", added)
    assert tok.token_to_id("<img>") == n and tok.token_to_id("<IMG_CONTEXT>") == n + 1
    ids = tok.encode("see <img><IMG_CONTEXT> and <|im_start|>", add_special_tokens=False).ids
    assert ids[-1] == sp.piece_to_id("<|im_start|>") and n in ids and n + 1 in ids  # each matched whole
    with pytest.raises(ValueError, match="follow on from its"):
        spm_to_tokenizer(tmp_path / "tokenizer.model", {n + 1: ("<img>", True)})


@pytest.mark.parametrize("bad, match", [
    (dict(model_type="unigram"), "not BPE"),
    (dict(normalization_rule_name="nmt_nfkc"), "precompiled character map"),
])
def test_models_it_cannot_reproduce_are_refused(tmp_path, bad, match):
    train_spm(tmp_path / "tokenizer.model", vocab_size=500, **{**LLAMA_LIKE, **bad})
    with pytest.raises(ValueError, match=match):
        spm_to_tokenizer(tmp_path / "tokenizer.model")


def test_a_file_that_is_not_a_model_is_a_one_line_error(tmp_path):
    bad = tmp_path / "tokenizer.model"
    bad.write_bytes(b"\x0a\xff\xff\xff")  # a field that claims more bytes than the file has
    with pytest.raises(ValueError, match=f"{bad}: truncated protobuf"):
        read_model(bad)
    bad.write_bytes(b"")
    with pytest.raises(ValueError, match="no pieces"):
        read_model(bad)
    bad.write_bytes(b"\x0a\x04\x0a\x02\xff\xfe")  # a piece whose text is not UTF-8
    with pytest.raises(ValueError, match=f"{bad}: not a sentencepiece model .a piece is not UTF-8"):
        read_model(bad)


def test_a_released_internlm2_directory_loads_with_its_bos_and_keeps_it_when_saved(tmp_path):
    from vlm_testlib import internlm2_llm_config, internlm2_tokenizer_dir, internvl_dir

    from vlm import encode_prompt

    src = tmp_path / "released"
    src.mkdir()
    sp, vocab = internlm2_tokenizer_dir(src, LINES)
    internvl_dir(src, internlm2_llm_config(vocab), "internlm2-chat")
    model, tok = load_pretrained(src)
    assert tok.bos_token == "<s>" and tok.template.name == "chatml"
    ids = encode_prompt(tok, [{"role": "user", "content": "Is the light red?"}], 0)
    assert ids[:2] == [sp.bos_id(), sp.piece_to_id("<|im_start|>")]  # <s> opens the conversation, as InternLM2's
    header = sp.encode("user\n")
    assert ids[2 : 2 + len(header)] == header  # chat template writes it
    assert tok.img_context_id == vocab - 1 and tok.end_of_turn_id == sp.piece_to_id("<|im_end|>")
    assert model.cfg.lm.vocab_size == tok.vocab_size  # rows grown for the project's tokens the vocabulary lacks
    save_pretrained(model, tok, tmp_path / "saved")
    again = load_pretrained(tmp_path / "saved")[1]
    assert encode_prompt(again, [{"role": "user", "content": "Is the light red?"}], 0) == ids
    # The project's tokens and the config's added ones (<s>, <img>, ...) are matched whole; sentencepiece spells them.
    whole = (*SPECIAL_TOKENS, "<unk>", "<s>", "</s>")
    plain = [t for t in LINES if not any(s in t for s in whole)]
    assert len(plain) > 1000 and all(again.encode(t) == sp.encode(t) for t in plain)
    (src / "tokenizer_config.json").write_text('{"added_tokens_decoder": {"5": 3}}')
    with pytest.raises(ValueError, match="tokenizer_config.json: 'added_tokens_decoder' must map"):
        load_pretrained(src)
    (src / "tokenizer_config.json").write_text('["a list"]')
    with pytest.raises(ValueError, match="tokenizer_config.json: not a JSON object"):
        load_pretrained(src)
    (src / "tokenizer_config.json").unlink()
    (src / "tokenizer.model").unlink()
    with pytest.raises(FileNotFoundError, match="no tokenizer.json or tokenizer.model"):
        load_pretrained(src)
