"""Grammar-constrained decoding of the `<trajectory>` block: a token-level automaton held as two tensors.

A character automaton for the waypoint list this project writes, `[(x1, y1), (x2, y2), ..., (x6, y6)]` with every
number `-?D{1,3}.D…D` with the checkpoint's count of decimals (`data.text.format_trajectory`), is lifted to tokens
once: for every automaton state and every vocabulary token, the token is allowed when each of its characters is a legal next character, and the state it ends
in is recorded. Decoding then costs one gather and one masked fill per step, for all rows at once:

    logits = logits.masked_fill(~allowed[state], -inf)      # allowed [S, V] bool, state [B] long
    state  = step[state, token]                              # step [S, V] int16

State 0 is free text (everything allowed but `</trajectory>`); the `<trajectory>` token moves a row into the
automaton, the closing `]` to a state that allows only `</trajectory>`, and that token to one that allows only the
stop tokens. Nothing
before `<trajectory>` is constrained, so the reasoning is the model's own. Used by `drive-r1 eval
--constrain-trajectory` and, with `constrain_trajectory = true`, by `drive-r1 train grpo`: its rollouts are drawn
under the grammar and every log-prob pass (policy, old, reference) is that of the masked policy, through
`TokenGrammar.states`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

DIGITS = "0123456789"
INT_DIGITS = 3  # |x| < 1000 m, the parser's range
ALPHABET = set(DIGITS + "-.,() []")
FREE = 0


@dataclass
class TokenGrammar:
    """allowed [S, V] bool and step [S, V] int16 over token ids; state 0 is free text."""

    allowed: torch.Tensor
    step: torch.Tensor

    def to(self, device: torch.device) -> TokenGrammar:
        return TokenGrammar(self.allowed.to(device), self.step.to(device))

    def mask(self, logits: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """logits [B, V], state [B] -> logits with every token the state forbids at -inf."""
        return logits.masked_fill(~self.allowed[state], float("-inf"))

    def advance(self, state: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        """state [B], token [B] -> the next state [B]."""
        return self.step[state, token].long()

    def states(self, ids: torch.Tensor) -> torch.Tensor:
        """ids [B, T] (completions from state 0) -> [B, T] long, the state each token was drawn in: what a
        constrained sampler masked it by, for recomputing its log-probs (`grpo_core.logprobs`). One gather per
        column for all rows, as in decoding."""
        out = torch.zeros(ids.shape, dtype=torch.long, device=ids.device)
        state = out[:, 0].clone()
        for t in range(ids.shape[1] - 1):
            state = self.advance(state, ids[:, t])
            out[:, t + 1] = state
        return out


def waypoint_automaton(n_points: int = 6, decimals: int = 2) -> tuple[dict[tuple[int, str], int], int, int]:
    """The character automaton of `[(x, y), ...]` with `n_points` pairs, each number with exactly `decimals` digits
    after the point: ({(state, char): state}, start, accept).

    States are numbered from 1 (0 is kept for free text)."""
    trans: dict[tuple[int, str], int] = {}
    count = [0]

    def new() -> int:
        count[0] += 1
        return count[0]

    start = new()
    cur = start

    def literal(text: str) -> None:
        nonlocal cur
        for ch in text:
            nxt = new()
            trans[(cur, ch)] = nxt
            cur = nxt

    def number() -> None:  # -?D{1,INT_DIGITS}.D{decimals}
        nonlocal cur
        sign, ints = new(), [new() for _ in range(INT_DIGITS)]
        fracs, out = [new() for _ in range(decimals)], new()
        trans[(cur, "-")] = sign
        for d in DIGITS:
            trans[(cur, d)] = ints[0]
            trans[(sign, d)] = ints[0]
            for a, b in zip(ints, ints[1:]):
                trans[(a, d)] = b
            for a, b in zip(fracs, fracs[1:] + [out]):
                trans[(a, d)] = b
        for i in ints:
            trans[(i, ".")] = fracs[0]
        cur = out

    for k in range(n_points):
        literal("[(" if k == 0 else ", (")
        number()
        literal(", ")
        number()
        literal(")")
    literal("]")
    return trans, start, cur


def trajectory_grammar(pieces: Sequence[str], open_id: int, close_id: int, stop_ids: Sequence[int],
                       n_points: int = 6, decimals: int = 2) -> TokenGrammar:
    """The token automaton for a vocabulary whose token i decodes to pieces[i] (special tokens by their names).

    open_id / close_id: the single tokens `<trajectory>` and `</trajectory>`; stop_ids: what may end the answer."""
    if decimals < 1:
        raise ValueError(f"waypoint decimals must be at least 1, got {decimals}")
    trans, start, accept = waypoint_automaton(n_points, decimals)
    n_char = max(max(s for s, _ in trans), max(trans.values())) + 1  # 0 = free, 1 .. accept
    closed, n_states = n_char, n_char + 1  # after </trajectory>: only a stop token
    vocab = len(pieces)
    allowed = torch.zeros(n_states, vocab, dtype=torch.bool)
    step = torch.zeros(n_states, vocab, dtype=torch.int16)  # S is about 123: int16 keeps a 151k vocab at 37 MB
    allowed[FREE] = True
    allowed[FREE, close_id] = False  # no `</trajectory>` before `<trajectory>` (a stop token: it would end the row)
    step[FREE, open_id] = start
    candidates = [i for i, p in enumerate(pieces) if p and set(p) <= ALPHABET and i not in (open_id, close_id)]
    for s in range(1, n_char):
        if s == accept:
            continue
        for i in candidates:
            cur: int | None = s
            for ch in pieces[i]:
                cur = trans.get((cur, ch))
                if cur is None:
                    break
            if cur is not None:
                allowed[s, i] = True
                step[s, i] = cur
    # A state that no token can leave (the vocabulary lacks the piece it needs) is a dead end: forbid every token
    # that leads into one, until none is left, so that a constrained row can always go on.
    while True:
        dead = [s for s in range(1, n_char) if s != accept and not bool(allowed[s].any())]
        into = allowed & torch.isin(step, torch.tensor(dead, dtype=step.dtype)) if dead else None
        if into is None or not bool(into[1:].any()):
            break
        into[FREE] = False
        allowed &= ~into
    if not bool(allowed[start].any()):
        raise ValueError("this vocabulary cannot write the waypoint list: no token path reaches its end")
    allowed[accept, close_id] = True
    step[accept, close_id] = closed
    stops = list(stop_ids)
    allowed[closed, stops] = True
    step[closed, stops] = FREE  # the row has ended; the state no longer matters
    return TokenGrammar(allowed, step)


__all__ = ["TokenGrammar", "trajectory_grammar", "waypoint_automaton"]
