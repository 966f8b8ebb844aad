"""Chat templates as InternVL2 uses them (REFERENCE.md section 2), chosen by the tokenizer's `template`:

    chatml (1B's Hermes-2, 2B's internlm2-chat):
        <|im_start|>system\n{SYS}<|im_end|><|im_start|>user\n{Q}<|im_end|><|im_start|>assistant\n{A}<|im_end|>
    phi3 (4B's phi3-chat):
        <|system|>\n{SYS}<|end|><|user|>\n{Q}<|end|><|assistant|>\n{A}<|end|>

No newline after the end token. A tokenizer with a BOS token (`Tokenizer.bos_id`, InternLM2's <s>) opens the
conversation with it, as InternLM2's chat template does. Each `<image>` placeholder in a message becomes `<img>` + `<IMG_CONTEXT>` x n +
`</img>`. Text pieces are encoded in one batch call; the image blocks are spliced as ids, never as text.
"""

from __future__ import annotations

from typing import Sequence

from .tokenizer import CHAT_TEMPLATES, IMG_CONTEXT, IMG_END, IMG_START, ROLES, ChatTemplate, Tokenizer

IMAGE_PLACEHOLDER = "<image>"  # the same literal as data.text.IMAGE_PLACEHOLDER
Message = dict  # {"role": "system" | "user" | "assistant", "content": str}


def _image_counts(messages: Sequence[Message], image_tokens: int | Sequence[int]) -> list[int]:
    n_images = sum(m["content"].count(IMAGE_PLACEHOLDER) for m in messages)
    if isinstance(image_tokens, int):
        return [image_tokens] * n_images
    counts = list(image_tokens)
    if len(counts) != n_images:
        raise ValueError(f"{n_images} {IMAGE_PLACEHOLDER} placeholders in the messages but {len(counts)} images")
    return counts


def _encode(
    tok: Tokenizer, messages: Sequence[Message], image_tokens: int | Sequence[int], generation_prompt: bool
) -> tuple[list[int], list[bool]]:
    for i, m in enumerate(messages):
        if m.get("role") not in ROLES:
            raise ValueError(f"message {i}: role {m.get('role')!r} is not one of {list(ROLES)}")
    counts = iter(_image_counts(messages, image_tokens))
    t = tok.template
    # Every message is: <open> header-text  content-piece (<image block> content-piece)* <end>
    pieces_per_msg = [m["content"].split(IMAGE_PLACEHOLDER) for m in messages]
    texts = [t.opens[m["role"]][1] for m in messages] + [p for pieces in pieces_per_msg for p in pieces]
    if generation_prompt:
        texts.append(t.opens["assistant"][1])
    enc = iter(tok.encode_batch(texts))
    headers = [next(enc) for _ in messages]
    ids: list[int] = [] if tok.bos_id is None else [tok.bos_id]
    mask: list[bool] = [False] * len(ids)
    for m, header, pieces in zip(messages, headers, pieces_per_msg):
        train = m["role"] == "assistant"
        ids.append(tok.token_id(t.opens[m["role"]][0]))
        ids.extend(header)
        mask.extend([False] * (1 + len(header)))
        for j, _ in enumerate(pieces):
            if j > 0:
                block = [tok.img_start_id] + [tok.img_context_id] * next(counts) + [tok.img_end_id]
                ids.extend(block)
                mask.extend([train] * len(block))
            piece = next(enc)
            ids.extend(piece)
            mask.extend([train] * len(piece))
        ids.append(tok.end_of_turn_id)
        mask.append(train)
    if generation_prompt:
        ids.append(tok.token_id(t.opens["assistant"][0]))
        ids.extend(next(enc))
        mask.extend([False] * (len(ids) - len(mask)))
    return ids, mask


def encode_chat(
    tok: Tokenizer, messages: Sequence[Message], image_tokens: int | Sequence[int] = 0
) -> tuple[list[int], list[bool]]:
    """Token ids of a whole conversation and the assistant-span mask SFT trains on: True on each assistant
    message's content tokens and its closing end token (<|im_end|> in chatml), False on headers, system and user
    turns.

    image_tokens: <IMG_CONTEXT> count per `<image>` placeholder (one int for all, or one per image in order).
    """
    return _encode(tok, messages, image_tokens, generation_prompt=False)


def encode_prompt(tok: Tokenizer, messages: Sequence[Message], image_tokens: int | Sequence[int] = 0) -> list[int]:
    """Prompt ids for generation: the messages, then the assistant header (`<|im_start|>assistant\\n` in chatml)."""
    return _encode(tok, messages, image_tokens, generation_prompt=True)[0]


def render(messages: Sequence[Message], image_tokens: int | Sequence[int] = 0, generation_prompt: bool = False,
           template: ChatTemplate = CHAT_TEMPLATES["chatml"]) -> str:
    """The same conversation as text (image blocks written out); encoding it gives the ids of `encode_chat`."""
    counts = iter(_image_counts(messages, image_tokens))
    out = []
    for m in messages:
        pieces = m["content"].split(IMAGE_PLACEHOLDER)
        content = pieces[0] + "".join(IMG_START + IMG_CONTEXT * next(counts) + IMG_END + p for p in pieces[1:])
        start, header = template.opens[m["role"]]
        out.append(f"{start}{header}{content}{template.end}")
    if generation_prompt:
        out.append("".join(template.opens["assistant"]))
    return "".join(out)
