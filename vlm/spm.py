"""A sentencepiece `tokenizer.model` as a `tokenizers` BPE, without the sentencepiece library.

InternLM2 (the LM of InternVL2-2B) publishes its tokenizer only as a sentencepiece BPE model; transformers turns it
into a fast tokenizer with InternLM2's `InternLM2Converter` (tokenization_internlm2_fast.py, after transformers'
LlamaConverter). This does the same conversion from the file's bytes:

- the vocabulary is the model's pieces in id order, each piece's id its row in the embeddings;
- the merges come from the vocabulary: every split of a piece into two pieces of the vocabulary is a merge,
  ranked by the merged piece's score, highest first (transformers' `SentencePieceExtractor`); sentencepiece's BPE
  encoder merges the pair whose result scores highest, so the two agree;
- unknown characters fall back to their UTF-8 bytes (`<0xNN>` pieces) when the model was trained with
  `byte_fallback`;
- spaces become `▁`, with one prepended when the model adds a dummy prefix, after dropping leading and trailing
  spaces and folding runs of them when it removes extra whitespace; decoding undoes the first two;
- user-defined pieces are matched whole before BPE, as sentencepiece does.

The file is a protobuf (sentencepiece_model.proto, `ModelProto`); the few fields used are read by a small wire-format
reader. Normalisations this cannot reproduce (a precompiled character map such as nmt_nfkc) are refused with an
error naming the field, rather than encoding differently from the model.
"""

from __future__ import annotations

import struct
from pathlib import Path

from tokenizers import AddedToken, Regex, decoders, normalizers
from tokenizers import Tokenizer as HFTokenizer
from tokenizers.models import BPE

SPACE = "\u2581"  # ▁, sentencepiece's whitespace symbol
# SentencePiece.Type
NORMAL, UNKNOWN, CONTROL, USER_DEFINED, UNUSED, BYTE = 1, 2, 3, 4, 5, 6
BPE_MODEL = 2  # TrainerSpec.ModelType


def _fields(buf: bytes, where: str) -> list[tuple[int, int | bytes]]:
    """The (field number, value) pairs of one protobuf message: varints as int, length-delimited fields as bytes,
    fixed32 as its 4 raw bytes."""
    out, i, n = [], 0, len(buf)

    def varint() -> int:
        nonlocal i
        shift = value = 0
        while True:
            if i >= n:
                raise ValueError(f"{where}: truncated protobuf varint")
            b = buf[i]
            i += 1
            value |= (b & 0x7F) << shift
            if b < 0x80:
                return value
            shift += 7
            if shift > 63:
                raise ValueError(f"{where}: malformed protobuf varint")

    while i < n:
        key = varint()
        field, wire = key >> 3, key & 7
        if wire == 0:
            out.append((field, varint()))
        elif wire == 2:
            size = varint()
            if i + size > n:
                raise ValueError(f"{where}: truncated protobuf field {field}")
            out.append((field, buf[i : i + size]))
            i += size
        elif wire == 5:
            if i + 4 > n:
                raise ValueError(f"{where}: truncated protobuf field {field}")
            out.append((field, buf[i : i + 4]))
            i += 4
        elif wire == 1:
            if i + 8 > n:
                raise ValueError(f"{where}: truncated protobuf field {field}")
            out.append((field, buf[i : i + 8]))
            i += 8
        else:
            raise ValueError(f"{where}: not a sentencepiece model (protobuf wire type {wire} in field {field})")
    return out


def read_model(path: str | Path) -> dict:
    """The parts of a sentencepiece ModelProto a BPE conversion needs: pieces [(text, score, type)], model_type,
    byte_fallback, unk_id, add_dummy_prefix, remove_extra_whitespaces, escape_whitespaces, normalizer name and
    whether it has a precompiled character map. Absent fields take the proto's defaults."""
    path = Path(path)
    try:
        return _read_model(path.read_bytes(), str(path))
    except UnicodeDecodeError as e:
        raise ValueError(f"{path}: not a sentencepiece model (a piece is not UTF-8: {e.reason})") from None


def _read_model(buf: bytes, where: str) -> dict:
    pieces: list[tuple[str, float, int]] = []
    # proto2 defaults (sentencepiece_model.proto)
    info = {"model_type": 1, "byte_fallback": False, "unk_id": 0, "add_dummy_prefix": True,
            "remove_extra_whitespaces": True, "escape_whitespaces": True, "normalizer": "", "charsmap": False}
    for field, value in _fields(buf, where):
        if field == 1:  # repeated SentencePiece pieces
            text, score, kind = "", 0.0, NORMAL
            for f, v in _fields(value, where):
                if f == 1:
                    text = v.decode("utf-8")
                elif f == 2:
                    score = struct.unpack("<f", v)[0]
                elif f == 3:
                    kind = v
            pieces.append((text, score, kind))
        elif field == 2:  # TrainerSpec
            for f, v in _fields(value, where):
                if f == 3:
                    info["model_type"] = v
                elif f == 35:
                    info["byte_fallback"] = bool(v)
                elif f == 40:
                    info["unk_id"] = v
        elif field == 3:  # NormalizerSpec
            for f, v in _fields(value, where):
                if f == 1:
                    info["normalizer"] = v.decode("utf-8")
                elif f == 2:
                    info["charsmap"] = len(v) > 0
                elif f == 3:
                    info["add_dummy_prefix"] = bool(v)
                elif f == 4:
                    info["remove_extra_whitespaces"] = bool(v)
                elif f == 5:
                    info["escape_whitespaces"] = bool(v)
    if not pieces:
        raise ValueError(f"{where}: not a sentencepiece model (no pieces)")
    info["pieces"] = pieces
    return info


def bpe_merges(vocab: dict[str, int], scores: list[float]) -> list[tuple[str, str]]:
    """Every (left, right) whose concatenation is a piece, ordered by that piece's score, highest first (ties: the
    longer left part, then the longer right part, then the pieces' ids), as transformers' SentencePieceExtractor
    orders them."""
    ranked = []
    for piece, pid in vocab.items():
        for k in range(1, len(piece)):
            left, right = piece[:k], piece[k:]
            if left in vocab and right in vocab:
                ranked.append((-scores[pid], -len(left), -len(right), vocab[left], vocab[right], left, right))
    ranked.sort()
    return [(r[5], r[6]) for r in ranked]


def spm_to_tokenizer(path: str | Path, added: dict[int, tuple[str, bool]] | None = None) -> HFTokenizer:
    """A sentencepiece BPE model file -> a `tokenizers.Tokenizer` that encodes text to the same ids.

    added: {id: (content, special)} from a checkpoint's tokenizer_config.json (`added_tokens_decoder`). An id inside
    the model's vocabulary renames that piece (InternLM2Converter does the same); ids past it must follow on from
    it, in order, and are appended. Every added token is matched whole before BPE."""
    where = str(path)
    info = read_model(path)
    if info["model_type"] != BPE_MODEL:
        raise ValueError(f"{where}: a sentencepiece model of type {info['model_type']}, not BPE (2); only BPE models "
                         "are converted")
    if info["charsmap"]:
        raise ValueError(f"{where}: normalizer_spec has a precompiled character map ({info['normalizer']!r}); "
                         "only identity normalisation is converted")
    if not info["escape_whitespaces"]:
        raise ValueError(f"{where}: normalizer_spec.escape_whitespaces is off; it is not converted")
    pieces = list(info["pieces"])
    added = dict(added or {})
    size = len(pieces)
    for i in sorted(added):
        if 0 <= i < size:
            pieces[i] = (added[i][0], pieces[i][1], pieces[i][2])
    extra = sorted(i for i in added if i >= size)
    if extra != list(range(size, size + len(extra))) or any(i < 0 for i in added):
        raise ValueError(f"{where}: added tokens must take ids in the vocabulary or follow on from its {size} "
                         f"pieces; got ids {extra[:4]}{'...' if len(extra) > 4 else ''}")
    vocab: dict[str, int] = {}
    for i, (text, _, _) in enumerate(pieces):
        if text in vocab:
            raise ValueError(f"{where}: piece {text!r} appears twice (ids {vocab[text]} and {i})")
        vocab[text] = i
    scores = [s for _, s, _ in pieces]
    # Only NORMAL pieces are what BPE merges build; a merge into a control, user-defined or byte piece would let
    # text reach it, which sentencepiece never does.
    mergeable = {t: i for i, (t, _, kind) in enumerate(pieces) if kind == NORMAL and i not in added}
    merges = bpe_merges(mergeable, scores)
    unk = pieces[info["unk_id"]][0] if 0 <= info["unk_id"] < size else None
    tok = HFTokenizer(BPE(vocab, merges, unk_token=unk, fuse_unk=True, byte_fallback=info["byte_fallback"]))
    norm = []
    if info["remove_extra_whitespaces"]:  # sentencepiece drops leading and trailing spaces and folds runs of them
        norm += [normalizers.Replace(Regex(r"\A +| +\z"), ""), normalizers.Replace(Regex(" {2,}"), " ")]
    if info["add_dummy_prefix"]:
        norm.append(normalizers.Prepend(SPACE))
    tok.normalizer = normalizers.Sequence([*norm, normalizers.Replace(" ", SPACE)])
    dec = [decoders.Replace(SPACE, " "), decoders.ByteFallback(), decoders.Fuse()]
    if info["add_dummy_prefix"]:
        dec.append(decoders.Strip(content=" ", left=1))
    tok.decoder = decoders.Sequence(dec)
    # sentencepiece extracts user-defined pieces whole; the checkpoint's added tokens are matched first as well.
    whole = [AddedToken(t, special=False, normalized=False) for i, (t, _, kind) in enumerate(pieces)
             if kind == USER_DEFINED and i not in added]
    whole += [AddedToken(added[i][0], special=added[i][1], normalized=False) for i in sorted(added) if i < size]
    if whole:
        tok.add_tokens(whole)
    for i in extra:
        content, special = added[i]
        tok.add_tokens([AddedToken(content, special=special, normalized=False)])
        if tok.token_to_id(content) != i:
            raise ValueError(f"{where}: added token {content!r} should take id {i}, got {tok.token_to_id(content)}")
    return tok
