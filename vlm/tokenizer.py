"""A thin layer over `tokenizers`: train a byte-level BPE for micro models, or load any tokenizer.json, and make
sure the project's special tokens exist."""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import torch
from tokenizers import Tokenizer as HFTokenizer
from tokenizers import decoders, models, pre_tokenizers, trainers

from .spm import spm_to_tokenizer

PAD = "<|endoftext|>"  # Qwen2's pad / end-of-text token
IM_START, IM_END = "<|im_start|>", "<|im_end|>"
IMG_START, IMG_END, IMG_CONTEXT = "<img>", "</img>", "<IMG_CONTEXT>"
THINK_OPEN, THINK_CLOSE = "<think>", "</think>"
TRAJ_OPEN, TRAJ_CLOSE = "<trajectory>", "</trajectory>"
# The special tokens a tokenizer trained here starts with (ids 0-9, in this order).
SPECIAL_TOKENS = (PAD, IM_START, IM_END, IMG_START, IMG_END, IMG_CONTEXT, THINK_OPEN, THINK_CLOSE, TRAJ_OPEN, TRAJ_CLOSE)
# Those every tokenizer must have, whatever its chat template; the template's own (ChatML's <|im_start|> and
# <|im_end|>, or phi3's) are added by `use_template`, so a Phi-3 vocabulary gets no unused ChatML rows.
PROJECT_TOKENS = tuple(t for t in SPECIAL_TOKENS if t not in (IM_START, IM_END))
ROLES = ("system", "user", "assistant")


def umask() -> int:
    """This process's umask (reading it means setting it, so it is set back at once). Files written through a
    private temp file are chmod-ed to what a plain open would have given them."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@dataclass(frozen=True)
class ChatTemplate:
    """How a conversation becomes tokens: each message opens with a special token and a header text, and closes
    with the `end` token (no newline after it). `vlm.chat` encodes with the tokenizer's template."""

    name: str
    opens: dict[str, tuple[str, str]]  # role -> (the special token that opens its message, the text after it)
    end: str  # the special token that ends every message, and so the assistant's turn

    @property
    def special_tokens(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys([t for t, _ in self.opens.values()] + [self.end]))


CHAT_TEMPLATES = {
    # InternVL2-1B's Hermes-2 and 2B's internlm2-chat: <|im_start|>user\n{Q}<|im_end|><|im_start|>assistant\n
    "chatml": ChatTemplate("chatml", {r: (IM_START, f"{r}\n") for r in ROLES}, IM_END),
    # InternVL2-4B's phi3-chat: <|user|>\n{Q}<|end|><|assistant|>\n
    "phi3": ChatTemplate("phi3", {r: (f"<|{r}|>", "\n") for r in ROLES}, "<|end|>"),
}
# An InternVL2 config.json's "template" -> ours (InternVL's conversation.py names).
INTERNVL_TEMPLATES = {"Hermes-2": "chatml", "internlm2-chat": "chatml", "phi3-chat": "phi3"}


class Tokenizer:
    def __init__(self, tok: HFTokenizer, template: str = "chatml", bos: str | None = None) -> None:
        self.tok = tok
        # The token every conversation opens with, when the checkpoint's tokenizer adds one (InternLM2's <s>:
        # tokenizer_config.json's add_bos_token); None = none (Qwen2, and every tokenizer trained here).
        self.bos_id = None if bos is None else self.token_id(bos)
        self.added: list[str] = []  # the project's special tokens this tokenizer did not have, in the order added
        self._add_missing(PROJECT_TOKENS)
        self.pad_id = self.token_id(PAD)
        self.img_start_id, self.img_end_id = self.token_id(IMG_START), self.token_id(IMG_END)
        self.img_context_id = self.token_id(IMG_CONTEXT)
        self.use_template(template)

    def _add_missing(self, tokens: Sequence[str]) -> None:
        missing = [t for t in tokens if self.tok.token_to_id(t) is None]
        if missing:
            # Added tokens are matched before BPE, so "<think>" is always one id and never split.
            self.tok.add_special_tokens(missing)
            self.added += missing

    def use_template(self, name: str) -> None:
        """Encode chats with CHAT_TEMPLATES[name] from now on (its tokens are added if the vocabulary lacks them)."""
        if name not in CHAT_TEMPLATES:
            raise ValueError(f"unknown chat template {name!r}; expected one of {sorted(CHAT_TEMPLATES)}")
        self.template = CHAT_TEMPLATES[name]
        self._add_missing(self.template.special_tokens)
        self.end_of_turn_id = self.token_id(self.template.end)  # ends the assistant's turn: SFT targets and stops

    # ---- construction ----------------------------------------------------------------------------------------
    @classmethod
    def train_bpe(cls, texts: Iterable[str], vocab_size: int) -> Tokenizer:
        """Byte-level BPE (GPT-2/Qwen2 style: every byte is a base symbol, so any text encodes)."""
        tok = HFTokenizer(models.BPE())
        # Digits are NOT split one by one (Qwen2's released tokenizer does split them; load its tokenizer.json for
        # real checkpoints). For micro models trained from scratch on a CPU budget, BPE's multi-digit tokens made
        # shorter sequences and learned faster: a no-CoT planner after 200 steps had L2 avg 1.27 m with BPE
        # numbers against 1.55 m with split digits, on the same 100 val samples.
        tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
        tok.decoder = decoders.ByteLevel()
        alphabet = pre_tokenizers.ByteLevel.alphabet()
        if vocab_size < len(alphabet) + len(SPECIAL_TOKENS):
            raise ValueError(f"vocab_size {vocab_size} < the {len(alphabet) + len(SPECIAL_TOKENS)} base symbols")
        trainer = trainers.BpeTrainer(
            vocab_size=vocab_size, special_tokens=list(SPECIAL_TOKENS), initial_alphabet=alphabet, show_progress=False
        )
        tok.train_from_iterator(texts, trainer=trainer)
        return cls(tok)

    @classmethod
    def from_file(cls, path: str | os.PathLike, template: str = "chatml", bos: str | None = None) -> Tokenizer:
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no tokenizer file")
        try:
            tok = HFTokenizer.from_file(str(path))
        except Exception as e:  # tokenizers raises its own exception type on a malformed file
            raise ValueError(f"{path}: not a valid tokenizer.json ({e})") from None
        return cls(tok, template, bos)

    @classmethod
    def from_sentencepiece(cls, path: str | os.PathLike, added: dict[int, tuple[str, bool]] | None = None,
                           template: str = "chatml", bos: str | None = None) -> Tokenizer:
        """A sentencepiece BPE `tokenizer.model` (InternLM2's), converted as InternLM2's fast tokenizer converts it
        (`vlm.spm`); `added`: tokenizer_config.json's added tokens {id: (content, special)}."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no tokenizer file")
        return cls(spm_to_tokenizer(path, added), template, bos)

    @property
    def bos_token(self) -> str | None:
        return None if self.bos_id is None else self.tok.id_to_token(self.bos_id)

    def save(self, path: str | os.PathLike) -> None:
        path = Path(path)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name + ".", suffix=".tmp")
        os.close(fd)
        try:
            self.tok.save(tmp)
            os.chmod(tmp, 0o666 & ~umask())  # mkstemp's file is private; the renamed one should not be
            os.replace(tmp, path)
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)

    # ---- use ---------------------------------------------------------------------------------------------------
    @property
    def vocab_size(self) -> int:
        return self.tok.get_vocab_size(with_added_tokens=True)

    def token_id(self, token: str) -> int:
        i = self.tok.token_to_id(token)
        if i is None:
            raise KeyError(f"token {token!r} is not in the vocabulary")
        return i

    def encode(self, text: str) -> list[int]:
        return self.tok.encode(text, add_special_tokens=False).ids

    def encode_with_offsets(self, text: str) -> tuple[list[int], list[tuple[int, int]]]:
        """(ids, [(start, end)] character span of each token in `text`)."""
        enc = self.tok.encode(text, add_special_tokens=False)
        return enc.ids, [tuple(o) for o in enc.offsets]

    def encode_batch(self, texts: Sequence[str]) -> list[list[int]]:
        return [e.ids for e in self.tok.encode_batch(list(texts), add_special_tokens=False)]

    def number_values(self) -> torch.Tensor:
        """[vocab_size] float32: the value of every token that is a run of digits (an optional leading space
        allowed: "7", "12", " 42"), NaN for all others. A fraction token after the point ("05") gets its integer
        value, which orders the fractions correctly when they all have the same number of digits (the micro BPE
        writes two-decimal fractions as one token; Qwen2's tokenizer writes one digit per token)."""
        vals = torch.full((self.vocab_size,), float("nan"))
        for i in self.tok.get_vocab(with_added_tokens=False).values():
            text = self.tok.decode([i])
            digits = text[1:] if text.startswith(" ") else text
            if digits.isascii() and digits.isdigit():
                vals[i] = float(digits)
        return vals

    def decode(self, ids: Sequence[int], skip_special_tokens: bool = False) -> str:
        return self.tok.decode(list(ids), skip_special_tokens=skip_special_tokens)

    def decode_batch(self, ids: Sequence[Sequence[int]], skip_special_tokens: bool = False) -> list[str]:
        return self.tok.decode_batch([list(x) for x in ids], skip_special_tokens=skip_special_tokens)
