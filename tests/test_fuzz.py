"""Fuzz: 10,000 mutated outputs plus hypothesis strings through parser -> rewards -> score, never raising, every
reward inside its documented range and every metric finite or None."""

from __future__ import annotations

import math
import re

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from test_rewards_helpers import agent, sample

from data.text import format_decision, format_trajectory
from rewards.cli import score_predictions
from rewards.parse import STATUSES, parse_output
from rewards.rewards import compute_rewards

RANGES = {"trajectory": (0.0, 1.0), "format": (0.0, 1.0), "repetition": (-1.0, 0.0), "meta_action": (0.0, 1.0)}
TAGS = ["<think>", "</think>", "<trajectory>", "</trajectory>", "<|im_end|>"]
_NUM = re.compile(r"-?[0-9]+\.[0-9]+")
UNICODE = ["é", "⁄", "١", "\u00a0", "\u200b", "🚗", "\ufffd", "\x00", "Ⅷ", "−"]


def _valid(rng) -> str:
    pts = np.cumsum(rng.normal([2, 0], [1, 0.5], (6, 2)), 0)
    meta = {"lateral": "straight", "longitudinal": "keep speed"}
    think = " ".join(["The road ahead is clear."] * int(rng.integers(1, 4))) + " " + format_decision(meta)
    traj = format_trajectory(pts)
    return traj if rng.random() < 0.2 else f"<think>{think}</think>\n{traj}"


def _mutate(text: str, rng) -> str:
    kind = int(rng.integers(0, 11))
    n = len(text)
    if kind == 0:  # truncation
        return text[: int(rng.integers(0, n + 1))]
    if kind == 1:  # swapped / duplicated / dropped tags
        a, b = rng.choice(TAGS, 2)
        return text.replace(a, "\0").replace(b, a).replace("\0", b) if rng.random() < 0.5 else text.replace(a, a + a)
    if kind == 2:  # NaN / inf in place of a coordinate
        return _NUM.sub(str(rng.choice(["nan", "inf", "-inf", "NaN", "Infinity"])), text, count=int(rng.integers(1, 3)))
    if kind == 3:  # huge and tiny numbers
        return _NUM.sub(str(rng.choice(["1e308", "1e999", "-1e-400", "123456789012.5", "1001"])), text, count=1)
    if kind == 4:  # 5 or 7 points
        body = text[text.find("[") + 1 : text.find("]")]
        pairs = body.split("), (")
        pairs = pairs[:5] if rng.random() < 0.5 else pairs + ["1.00, 2.00"]
        return text.replace(body, "), (".join(pairs))
    if kind == 5:  # unicode sprinkled in
        i = int(rng.integers(0, n + 1))
        return text[:i] + rng.choice(UNICODE) + text[i:]
    if kind == 6:  # random byte-level garbage
        i = int(rng.integers(0, n + 1))
        return text[:i] + "".join(chr(int(c)) for c in rng.integers(0, 0x3000, int(rng.integers(1, 8)))) + text[i:]
    if kind == 7:  # delete a span
        i, j = sorted(rng.integers(0, n + 1, 2))
        return text[:i] + text[j:]
    if kind == 8:  # a degenerate loop of reasoning
        return text.replace("<think>", "<think>" + "go go go. " * int(rng.integers(1, 200)), 1)
    if kind == 9:  # brackets and separators
        return text.replace(rng.choice(["(", ")", ",", "[", "]"]), rng.choice(["", "((", ";", "[", " "]), 1)
    return text + rng.choice(["", "<|im_end|>", " trailing words", "\n\n", "<|im_end|><|im_end|>"])


def _samples(n):
    car = agent("car", 4.5, 1.9, {t: (2.0 * (t + 1) + 3.0, 1.0, 0.1) for t in range(6)})
    ped = agent("pedestrian", 0.7, 0.7, {t: (6.0, -1.0 + 0.3 * t, 1.5) for t in (0, 2, 4)}, "p")
    return [sample(f"s{i}", agents=[car, ped] if i % 2 else [], mask=[1, 1, 1, 1, 1, i % 7 != 0]) for i in range(n)]


def _check(texts, samples):
    parsed = [parse_output(t) for t in texts]
    assert all(p.status in STATUSES for p in parsed)
    total, comps = compute_rewards(parsed, samples)
    for name, (lo, hi) in RANGES.items():
        v = comps[name]
        assert np.isfinite(v).all() and (v >= lo).all() and (v <= hi).all(), name
    assert (total >= -1.0).all() and (total <= 3.0).all()
    r = score_predictions(samples, {s.id: t for s, t in zip(samples, texts)})
    for block in ("l2", "collision"):
        for v in r[block].values():
            assert v is None or (math.isfinite(v) and v >= 0.0)
    assert all(v is None or v <= 100.0 for v in r["collision"].values())
    assert 0 <= r["parse_failures"] <= len(samples)
    return parsed


def test_ten_thousand_mutations():
    rng = np.random.default_rng(0)
    texts = []
    for _ in range(10_000):
        t = _valid(rng)
        for _ in range(int(rng.integers(0, 4))):
            t = _mutate(t, rng)
        texts.append(t)
    statuses = set()
    for start in range(0, len(texts), 2000):
        chunk = texts[start : start + 2000]
        statuses |= {p.status for p in _check(chunk, _samples(len(chunk)))}
    # The mutations reach every failure mode the parser knows (not 'not_text', which needs a non-str).
    assert statuses >= set(STATUSES) - {"not_text", "missing"}


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.one_of(
    st.text(max_size=300),
    st.lists(st.sampled_from(TAGS + ["[", "]", "(", ")", ",", "1.5", "-2", "nan", " ", "Meta-action:", "stop"]),
             max_size=60).map("".join),
))
def test_hypothesis_strings(text):
    _check([text, text[::-1]], _samples(2))
    assert parse_output(None).status == "not_text"


def test_adversarial_long_inputs_stay_linear():
    # Each was quadratic (or worse) under some earlier regex; 1 MB must take well under a second or two, not minutes.
    import time

    cases = [
        "<think>" + "Meta-action: " * 80_000 + "</think>",
        "<think>Meta-action:" + " " * 1_000_000 + "x</think>",
        "<think>" + "left " * 200_000 + "</think>",
        "<trajectory>[" + "(1, 1), " * 120_000 + "]</trajectory>",
        "<trajectory>[" + "(" * 1_000_000 + "</trajectory>",
        "<trajectory>[" + " " * 1_000_000 + "x</trajectory>",
        "<trajectory>[(1, 2)]</trajectory>" + " " * 1_000_000 + "x",
    ]
    for text in cases:
        t0 = time.perf_counter()
        _check([text], _samples(1))
        assert time.perf_counter() - t0 < 20.0, text[:40]
