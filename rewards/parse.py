"""Parse a model's raw output into its reasoning, its 6 waypoints and a status. Never raises.

Accepted (the formats `data/text.py` writes, with slack for what sampling produces):
    <think>...</think>\\n<trajectory>[(x1, y1), ..., (x6, y6)]</trajectory>      (with CoT)
    <trajectory>[(x1, y1), ..., (x6, y6)]</trajectory>                          (trajectory only)
Tolerated: any whitespace around tags, brackets, parentheses and commas; `+`/`-` signs; ints, decimals and
exponents; text before/after the tags (the format reward is the strict check); a trailing EOS token.
Strict: each tag at most once, think before trajectory, open before close; exactly 6 (x, y) pairs inside one
`[...]`; every number finite and within +-MAX_ABS_COORD metres.

Statuses (`Parsed.status`), checked in this order:
    not_text        the input is not a str
    bad_structure   a tag repeated, unclosed, out of order, or the trajectory inside / before the think block
    no_trajectory   no trajectory tags at all
    bad_syntax      the trajectory body is not `[(num, num), ...]`
    bad_count       well-formed pairs, but not exactly 6
    non_finite      nan / inf, or a literal that overflows a float (1e999)
    out_of_range    a coordinate beyond +-MAX_ABS_COORD (no planner moves 1 km in 3 s; keeps every metric finite)
    ok
    missing         (set by `drive-r1 score` only) no prediction for this sample id
`think` is returned whenever the think block itself is well formed, even if the trajectory is not, so the
meta-action and repetition rewards still see the reasoning.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Iterable

import numpy as np

from data.schema import N_FUTURE
from data.text import THINK_CLOSE, THINK_OPEN, TRAJ_CLOSE, TRAJ_OPEN

MAX_ABS_COORD = 1000.0  # m
EOS_TOKENS = ("<|im_end|>", "<|end|>", "<|endoftext|>", "<|eot_id|>", "</s>")
STATUSES = (
    "ok", "not_text", "bad_structure", "no_trajectory", "bad_syntax", "bad_count", "non_finite", "out_of_range", "missing",
)

# [0-9], not \d: \d matches every Unicode digit and float() would accept them.
_NUM = r"[+-]?(?:[0-9]+(?:\.[0-9]*)?|\.[0-9]+)(?:[eE][+-]?[0-9]+)?|[+-]?(?i:nan|inf(?:inity)?)"
_PAIR = rf"\(\s*(?:{_NUM})\s*,\s*(?:{_NUM})\s*\)"
# No two whitespace runs may touch across an optional part (`\[\s*(...)?\s*\]` backtracks in O(n^2)).
_LIST_RE = re.compile(rf"\s*\[\s*(?:{_PAIR}(?:\s*,\s*{_PAIR})*\s*)?\]\s*")
_NUM_RE = re.compile(_NUM)


@dataclass(frozen=True)
class Parsed:
    think: str | None  # the text between <think> and </think>, or None
    points: np.ndarray | None  # [6, 2] float64 (x fwd, y left, m) when status == 'ok', else None
    status: str
    exact: bool = False  # nothing but whitespace outside the tags, except one trailing EOS (format reward)

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _once(text: str, tag: str) -> int:
    """Index of `tag` if it occurs exactly once, -1 if absent, -2 if repeated."""
    i = text.find(tag)
    if i < 0:
        return -1
    return i if text.find(tag, i + 1) < 0 else -2


def parse_points(body: str) -> tuple[np.ndarray | None, str]:
    """The trajectory body `[(x, y), ...]` -> ([6, 2] array or None, status)."""
    if _LIST_RE.fullmatch(body) is None:
        return None, "bad_syntax"
    nums = _NUM_RE.findall(body)
    if len(nums) != 2 * N_FUTURE:
        return None, "bad_count"
    pts = np.array([float(v) for v in nums], dtype=np.float64).reshape(N_FUTURE, 2)
    if not np.isfinite(pts).all():
        return None, "non_finite"
    if np.abs(pts).max() > MAX_ABS_COORD:
        return None, "out_of_range"
    return pts, "ok"


def parse_output(text: object) -> Parsed:
    if not isinstance(text, str):
        return Parsed(None, None, "not_text")
    to, tc = _once(text, THINK_OPEN), _once(text, THINK_CLOSE)
    jo, jc = _once(text, TRAJ_OPEN), _once(text, TRAJ_CLOSE)
    if (to == -1) != (tc == -1) or to == -2 or tc == -2 or (to >= 0 and tc < to):
        return Parsed(None, None, "bad_structure")
    think = text[to + len(THINK_OPEN) : tc] if to >= 0 else None
    if jo == -1 and jc == -1:
        return Parsed(think, None, "no_trajectory")
    if jo < 0 or jc < jo or (to >= 0 and jo < tc + len(THINK_CLOSE)):
        return Parsed(think, None, "bad_structure")
    points, status = parse_points(text[jo + len(TRAJ_OPEN) : jc])
    head = text[:to] if to >= 0 else text[:jo]
    gap = text[tc + len(THINK_CLOSE) : jo] if to >= 0 else ""
    tail = text[jc + len(TRAJ_CLOSE) :].strip()  # str.strip, not a regex: a regex tail check was O(n^2)
    exact = not head.strip() and not gap.strip() and (tail == "" or tail in EOS_TOKENS)
    return Parsed(think, points, status, exact)


def parse_many(texts: Iterable[object]) -> list[Parsed]:
    return [parse_output(t) for t in texts]


def points_array(parsed: list[Parsed]) -> tuple[np.ndarray, np.ndarray]:
    """-> (points [B, 6, 2] with zeros where parsing failed, ok [B] bool)."""
    pts = np.zeros((len(parsed), N_FUTURE, 2))
    ok = np.zeros(len(parsed), dtype=bool)
    for i, p in enumerate(parsed):
        if p.status == "ok":
            pts[i], ok[i] = p.points, True
    return pts, ok
