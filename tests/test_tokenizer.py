"""Tokenizer and ChatML template: ids equal the tokenizer's own encoding of the rendered text, the assistant mask
covers exactly the assistant content and its <|im_end|>."""

from __future__ import annotations

import pytest
from tokenizers import Tokenizer as HFTokenizer
from tokenizers import models, pre_tokenizers
from vlm_testlib import corpus, tiny_tokenizer

from vlm import Tokenizer, encode_chat, encode_prompt
from vlm.chat import render
from vlm.tokenizer import SPECIAL_TOKENS

MESSAGES = [
    {"role": "system", "content": "You are a driving planner."},
    {"role": "user", "content": "CAM_FRONT: <image>\nCAM_BACK: <image>\nMission Goal: LEFT"},
    {"role": "assistant", "content": "<think>Meta-action: left turn, keep speed.</think>\n<trajectory>[(1.00, 0.20)]</trajectory>"},
]


def test_special_tokens_are_single_ids():
    tok = tiny_tokenizer()
    for t in SPECIAL_TOKENS:
        assert tok.encode(t) == [tok.token_id(t)]
    ids = tok.encode("<think>keeps speed</think>")
    assert ids[0] == tok.token_id("<think>") and ids[-1] == tok.token_id("</think>")
    assert tok.decode(ids) == "<think>keeps speed</think>"


def test_byte_level_bpe_round_trips_any_text():
    tok = tiny_tokenizer()
    text = "Ünïcode, émoji 🚗 and numbers (12.34, -5.60)\n\tend"
    assert tok.decode(tok.encode(text)) == text
    assert len(tok.encode("the ego car keeps speed")) < len("the ego car keeps speed")  # merges were learned


def test_chat_ids_equal_encoding_of_rendered_text():
    tok = tiny_tokenizer()
    ids, mask = encode_chat(tok, MESSAGES, image_tokens=4)
    text = render(MESSAGES, image_tokens=4)
    assert text.startswith("<|im_start|>system\nYou are a driving planner.<|im_end|><|im_start|>user\nCAM_FRONT: <img>")
    assert "<|im_end|>\n" not in text  # Hermes-2: no newline after the separator
    assert ids == tok.encode(text)
    assert ids.count(tok.img_context_id) == 8 and len(mask) == len(ids)


def test_assistant_mask_covers_content_and_closing_im_end():
    tok = tiny_tokenizer()
    ids, mask = encode_chat(tok, MESSAGES, image_tokens=2)
    trained = [i for i, m in zip(ids, mask) if m]
    assert tok.decode(trained) == MESSAGES[2]["content"] + "<|im_end|>"
    first = mask.index(True)
    assert tok.decode(ids[:first]).endswith("<|im_start|>assistant\n")
    assert all(mask[first:])  # the assistant turn is last, so everything after its header is trained


def test_prompt_has_generation_header_and_per_image_counts():
    tok = tiny_tokenizer()
    ids = encode_prompt(tok, MESSAGES[:2], image_tokens=[3, 5])
    assert ids == tok.encode(render(MESSAGES[:2], image_tokens=[3, 5], generation_prompt=True))
    assert tok.decode(ids).endswith("<|im_end|><|im_start|>assistant\n")
    assert ids.count(tok.img_context_id) == 8
    with pytest.raises(ValueError, match="2 <image> placeholders in the messages but 1 images"):
        encode_prompt(tok, MESSAGES[:2], image_tokens=[3])
    with pytest.raises(ValueError, match="role 'bot'"):
        encode_prompt(tok, [{"role": "bot", "content": "x"}])


def test_save_load_and_foreign_tokenizer_gets_specials(tmp_path):
    tok = tiny_tokenizer()
    tok.save(tmp_path / "tokenizer.json")
    again = Tokenizer.from_file(tmp_path / "tokenizer.json")
    assert again.encode(corpus(1)[0]) == tok.encode(corpus(1)[0]) and again.vocab_size == tok.vocab_size
    foreign = HFTokenizer(models.BPE())
    foreign.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    foreign.save(str(tmp_path / "foreign.json"))
    loaded = Tokenizer.from_file(tmp_path / "foreign.json")
    assert loaded.encode("<IMG_CONTEXT>") == [loaded.img_context_id]
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(ValueError, match="bad.json: not a valid tokenizer.json"):
        Tokenizer.from_file(tmp_path / "bad.json")


def test_number_values_mark_exactly_the_digit_tokens():
    import math

    tok = tiny_tokenizer()
    vals = tok.number_values()
    assert vals.shape == (tok.vocab_size,)
    text = "(12.05, -7.30) the <think> 42 m"
    ids = tok.encode(text)
    pieces = [(tok.decode([i]), vals[i].item()) for i in ids]
    numbers = [(p, v) for p, v in pieces if not math.isnan(v)]
    assert all(float(p.strip()) == v for p, v in numbers)  # each digit token's value is its digits
    assert "".join(p.strip() for p, _ in numbers) == "120573042"  # every digit is in a number token...
    assert all(math.isnan(v) for p, v in pieces if not p.strip().isdigit())  # ...and nothing else is


@pytest.mark.parametrize("template, template_tokens", [("chatml", ["<|im_start|>", "<|im_end|>"]),
                                                       ("phi3", ["<|system|>", "<|user|>", "<|assistant|>", "<|end|>"])])
def test_a_foreign_vocabulary_gets_the_project_tokens_and_only_its_templates(template, template_tokens):
    # A released vocabulary without the project's tokens: they and the chat template's own are added, and no other
    # template's (a Phi-3 vocabulary needs no ChatML rows).
    foreign = HFTokenizer(models.BPE())
    foreign.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok = Tokenizer(foreign, template)
    project = [t for t in SPECIAL_TOKENS if t not in ("<|im_start|>", "<|im_end|>")]
    assert tok.added == project + template_tokens
    assert tok.end_of_turn_id == tok.token_id(template_tokens[-1])
