"""A number-token loss for SFT: the expected distance between the value a number token is worth and the target's.

Cross-entropy scores "12.41" written as "12.40" exactly as badly as "31.99": every wrong token is equally wrong.
For a planner that writes waypoints as text, that is the wrong geometry. This loss adds, at each target token that
is a number, E_p |v - v*|: the mean over the model's distribution p (a softmax over the number tokens only) of how
far each candidate's value v lies from the target's v*. It is the Wasserstein-1 distance between p and the target,
the "NTL-WAS" of Zausinger et al., "Regress, Don't Guess" (2024), and its gradient moves mass towards near values.

Values are read from the text, with the place of the token: a number token right after a "." token is a
fraction ("41" after "12." is worth 0.41, "4" after "12." 0.4); any other is an integer ("12" is worth 12). For a
tokenizer that writes the integer part and the fraction as one token each (the micro BPE this project trains),
E|v - v*| is then the expected error of that coordinate part in the data's unit (metres for waypoints). Qwen2's
tokenizer writes one digit per token; there every digit reads as 0-9 (or 0.d after the point), an ordinal distance
per digit rather than metres.

The planner's recipes start the loss at `<trajectory>` (`start_id`): the CoT's numbers are labels ("25 to 50 m
ahead" is one of four brackets), not quantities. Measured on the built-in world, the loss helped the no-CoT rows
and hurt the CoT rows, from `<trajectory>` on as much as on every number (docs/EXPERIMENTS.md, "What the world
affords, and a number-token loss"); every preset leaves it off.

Shapes: K = number tokens in the vocabulary, N = number targets in a batch.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import torch


@dataclass
class NumberTokens:
    ids: torch.Tensor  # [K] long: every token that is a run of digits (one optional leading space)
    values: torch.Tensor  # [2, K] float64: row 0 each token read as an integer, row 1 as the digits after a point
    point_ids: torch.Tensor  # [P] long: the point tokens ("." with an optional space); a number after one is a fraction
    vocab_size: int
    start_id: int | None = None  # when set, only the numbers after this token in their completion count

    @classmethod
    def from_vocab(cls, decode: Callable[[int], str], vocab_size: int, start_id: int | None = None) -> NumberTokens:
        """Scan a vocabulary through `decode(token id) -> text`. `start_id`: see the field."""
        ids, ints, fracs, points = [], [], [], []
        for i in range(vocab_size):
            text = decode(i)
            digits = text[1:] if text.startswith(" ") else text
            if digits.isascii() and digits.isdigit():
                ids.append(i)
                ints.append(float(digits))
                fracs.append(float(digits) / 10 ** len(digits))
            elif text.strip() == ".":
                points.append(i)
        if not ids:
            raise ValueError("the vocabulary has no number tokens; a number-token loss needs some")
        return cls(torch.tensor(ids), torch.tensor([ints, fracs], dtype=torch.float64),
                   torch.tensor(points, dtype=torch.long), vocab_size, start_id)

    def targets(self, ids: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """The number targets of a completion batch: (where [B, T] bool, kind [N] long 0 = integer / 1 = fraction,
        column [N] long: each target's index into `self.ids`). A completion's first token counts as an integer. With
        `start_id`, a number counts only after that token's first occurrence in its row."""
        col_of = torch.full((self.vocab_size,), -1, dtype=torch.long, device=ids.device)
        col_of[self.ids.to(ids.device)] = torch.arange(len(self.ids), device=ids.device)
        col = col_of[ids]  # [B, T]
        where = mask & (col >= 0)
        if self.start_id is not None:
            where &= (ids == self.start_id).cumsum(dim=1) > 0
        after_point = torch.zeros_like(mask)
        after_point[:, 1:] = torch.isin(ids[:, :-1], self.point_ids.to(ids.device))
        return where, after_point[where].long(), col[where]


def number_token_loss(
    hidden: torch.Tensor,  # [N, H]: the final hidden state that predicts each number target
    weight: torch.Tensor,  # [V, H]: the LM head
    numbers: NumberTokens,
    kind: torch.Tensor,  # [N] long: 0 integer, 1 fraction
    column: torch.Tensor,  # [N] long: the target token's index into numbers.ids
) -> torch.Tensor:
    """[N] (fp32, or fp64 for fp64 inputs): E_p |v - v*| under p = the softmax of the logits restricted to the
    number tokens (temperature 1)."""
    z = hidden @ weight[numbers.ids.to(weight.device)].to(hidden.dtype).t()  # [N, K]
    z = z.to(torch.promote_types(z.dtype, torch.float32))  # bf16 logits are softmaxed in fp32 (fp64 stays fp64)
    p = torch.softmax(z, dim=-1)  # [N, K]
    values = numbers.values.to(z.device, z.dtype)[kind]  # [N, K]: every candidate read in this target's place
    target = values.gather(1, column[:, None])  # [N, 1]
    return (p * (values - target).abs()).sum(dim=-1)  # [N]
