"""The four GRPO rewards of Drive-R1 and their weighted sum. Batch API: lists in, one float64 per completion out.

    trajectory   R = 2 e^{-d} / (1 + e^{-d})  in [0, 1]; 0 when the output does not parse
    format       1 for exactly <think>...</think><trajectory>[6 points]</trajectory> (+ optional EOS), else 0
    meta_action  0.5 [lateral matches] + 0.5 [longitudinal matches]  in [0, 1]
    repetition   -(0.5 * repeated-sentence fraction + 0.5 * repeated-n-gram fraction)  in [-1, 0]
and two that are not the paper's, off by default:
    collision    -1 when the planned ego box hits an agent (ST-P3 grid test) at a valid step the GT does not, else 0
    cue          0.5 [the CoT's decision names the reference's cue] + 0.5 [with the same facts]  in [0, 1]
The exact definitions, constants and sources are in rewards/README.md.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, fields
from typing import Any, Sequence

import numpy as np

from data.cot import cot_mode_of, parse_decision, parse_fact_line
from data.schema import LATERAL, LONGITUDINAL, PlanningSample
from data.text import DECISION_PREFIX

from .metrics import gt_arrays, step_collisions
from .parse import Parsed, parse_output, points_array

COMPONENTS = ("trajectory", "format", "repetition", "meta_action", "collision", "cue", "facts", "mode")
REPETITION_NGRAM = 4  # words; 4-grams ignore the short stock phrases any fluent text repeats
REPETITION_MIN_WORDS = 3  # shorter sentences ("Go.") are not counted as steps
DISTANCES = ("stacked", "mean")
SHAPES = ("paper", "linear")
LINEAR_FLOOR_M = 10.0  # the linear shape's d cap: R >= 1 - 10 / 2 = -4, also the score of a plan that fails to parse


def _as_parsed(items: Sequence[Parsed | str]) -> list[Parsed]:
    return [p if isinstance(p, Parsed) else parse_output(p) for p in items]


def trajectory_distance(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray, mode: str = "stacked") -> np.ndarray:
    """pred, gt [B, 6, 2], mask [B, 6] -> d [B].

    stacked: || (pred - gt) * mask ||_2 over all 12 coordinates (the paper's ||tau_hat - tau||_2).
    mean:    the mean over valid steps of the per-waypoint Euclidean error (ADE). No valid step -> d = 0.
    """
    if mode not in DISTANCES:
        raise ValueError(f"trajectory distance mode {mode!r} is not one of {list(DISTANCES)}")
    per_step_sq = ((pred - gt) ** 2).sum(-1) * mask  # [B, 6]
    if mode == "stacked":
        return np.sqrt(per_step_sq.sum(-1))
    return np.sqrt(per_step_sq).sum(-1) / np.maximum(mask.sum(-1), 1.0)


def trajectory_reward(
    parsed: Sequence[Parsed | str], samples: Sequence[PlanningSample], mode: str = "stacked", shape: str = "paper"
) -> np.ndarray:
    """[B], from d = `trajectory_distance(mode)`.

    paper:  2 e^{-d} / (1 + e^{-d}) in [0, 1]; 1 at d = 0, 0.538 at d = 1, 0 when parsing failed. Convex in d and
            flat for large d: a plan 6 m off scores about as a plan 3 m off, so the reward ignores the tail that a
            mean L2 counts (docs/EXPERIMENTS.md, "A linear trajectory reward").
    linear: 1 - min(d, 10) / 2 in [-4, 1]; the paper's tangent at d = 0 (1, slope -1/2), so every metre costs the
            same, up to 10 m; a plan that fails to parse scores as d = 10 m (-4). Not the paper's.
    """
    if shape not in SHAPES:
        raise ValueError(f"trajectory reward shape {shape!r} is not one of {list(SHAPES)}")
    pred, ok = points_array(_as_parsed(parsed))
    gt, mask = gt_arrays(samples)
    d = trajectory_distance(pred, gt, mask.astype(np.float64), mode)
    if shape == "linear":
        return 1.0 - np.where(ok, np.minimum(d, LINEAR_FLOOR_M), LINEAR_FLOOR_M) / 2.0
    e = np.exp(-d)  # d >= 0, so no overflow; underflow to 0 is the right limit
    return np.where(ok, 2.0 * e / (1.0 + e), 0.0)


def format_reward(items: Sequence[Parsed | str], require_think: bool = True) -> np.ndarray:
    """[B] in {0, 1}. require_think=True: `<think>` (non-blank) `</think>` `<trajectory>[6 points]</trajectory>`;
    False (no-CoT models): `<trajectory>[6 points]</trajectory>` alone. Whitespace between the blocks and one
    trailing EOS are allowed; any other text outside the tags scores 0."""
    out = np.zeros(len(items))
    for i, p in enumerate(_as_parsed(items)):
        has_think = p.think is not None and p.think.strip() != ""
        out[i] = float(p.ok and p.exact and (has_think if require_think else p.think is None))
    return out


def _phrase_re(vocab: Sequence[str]) -> re.Pattern:
    # Longest phrases first so "left lane change" is not read as "left"; \s+ tolerates any spacing.
    alts = sorted(vocab, key=len, reverse=True)
    return re.compile(r"\b(" + "|".join(r"\s+".join(map(re.escape, v.split())) for v in alts) + r")\b", re.I)


_LAT_RE, _LON_RE = _phrase_re(LATERAL), _phrase_re(LONGITUDINAL)
# "Meta-action:" also matches "meta action :", "META-ACTION:"; then "{lateral}, {longitudinal}" up to '.' or EOL.
# Every repeat is bounded and the groups cannot overlap their delimiters, so no input makes the match superlinear.
_DECISION_RE = re.compile(
    r"[\s-]{0,3}".join(map(re.escape, re.split(r"[\s-]+", DECISION_PREFIX.rstrip(":"))))
    + r"\s{0,3}:([^,\n]{0,64}),([^.\n]{0,64})",
    re.I,
)


def _norm(phrase: str) -> str:
    return " ".join(phrase.lower().split())


def parse_meta_action(think: str | None) -> tuple[str | None, str | None]:
    """(lateral, longitudinal) stated in the reasoning, each None when not found.

    The last decision line `Meta-action: {lateral}, {longitudinal}.` wins (case and spacing free). A component the
    line lacks, or states outside the vocabulary, falls back to the LAST vocabulary phrase anywhere in the think text.
    """
    if not think:
        return None, None
    lat = lon = None
    lines = _DECISION_RE.findall(think)
    if lines:
        a, b = _norm(lines[-1][0]), _norm(lines[-1][1])
        lat = a if a in LATERAL else None
        lon = b if b in LONGITUDINAL else None
    if lat is None:
        m = _LAT_RE.findall(think)
        lat = _norm(m[-1]) if m else None
    if lon is None:
        m = _LON_RE.findall(think)
        lon = _norm(m[-1]) if m else None
    return lat, lon


def meta_action_reward(parsed: Sequence[Parsed | str], samples: Sequence[PlanningSample]) -> np.ndarray:
    """[B] in {0, 0.5, 1}: 0.5 per matching component; no reasoning scores 0."""
    out = np.zeros(len(samples))
    for i, (p, s) in enumerate(zip(_as_parsed(parsed), samples)):
        lat, lon = parse_meta_action(p.think)
        out[i] = 0.5 * (lat == s.meta_action["lateral"]) + 0.5 * (lon == s.meta_action["longitudinal"])
    return out


_SENT_SPLIT = re.compile(r"[!?;\n]+|\.(?![0-9])")  # a '.' inside 2.5 does not end a sentence
_WORD = re.compile(r"[^\W_]+")


def repetition_score(think: str | None, n: int = REPETITION_NGRAM) -> float:
    """In [0, 1]: 0.5 * (repeated sentences / sentences) + 0.5 * (1 - distinct n-grams / n-grams)."""
    if not think:
        return 0.0
    sents = [" ".join(_WORD.findall(s.lower())) for s in _SENT_SPLIT.split(think)]
    sents = [s for s in sents if s.count(" ") + 1 >= REPETITION_MIN_WORDS]
    sent_rep = (len(sents) - len(set(sents))) / len(sents) if sents else 0.0
    words = _WORD.findall(think.lower())
    total = len(words) - n + 1
    ngram_rep = 1.0 - len(set(zip(*(words[k:] for k in range(n))))) / total if total > 0 else 0.0
    return 0.5 * sent_rep + 0.5 * ngram_rep


def repetition_penalty(parsed: Sequence[Parsed | str], n: int = REPETITION_NGRAM) -> np.ndarray:
    """[B] in [-1, 0]: minus `repetition_score` of the think text (0 without reasoning)."""
    return np.array([-repetition_score(p.think, n) for p in _as_parsed(parsed)], dtype=np.float64)


def collision_penalty(parsed: Sequence[Parsed | str], samples: Sequence[PlanningSample],
                      protocol: str = "stp3") -> np.ndarray:
    """[B] in {-1, 0}: -1 when the planned ego box overlaps an agent of the protocol's categories at a valid future
    step where the GT ego box does not (the ST-P3 grid test that the collision metric counts); 0 otherwise, and 0
    when the output does not parse (format and trajectory already score that)."""
    pts, ok = points_array(_as_parsed(parsed))
    _, mask = gt_arrays(samples)
    hit = step_collisions(pts, samples, protocol) & mask  # [B, 6]
    return np.where(ok & hit.any(1), -1.0, 0.0)


def reference_decisions(samples: Sequence[PlanningSample]) -> list[tuple[tuple[str, ...], str] | None]:
    """Each sample's reference decision ((cue family, facts...), action) from its CoT's decision sentence
    (`data.cot.parse_decision`; the short CoT, else the long), None where it has none in the built-in world's
    grammar (DriveLM text, say)."""
    out = []
    for s in samples:
        ref = parse_decision(s.cot.get("short") or s.cot.get("long") or "")
        out.append(None if ref is None or ref[0][0] == "unparsed" else ref)
    return out


def cue_reward(parsed: Sequence[Parsed | str], samples: Sequence[PlanningSample]) -> np.ndarray:
    """[B] in [0, 1]: 0.5 when the reasoning's decision sentence names the reference's cue family ("a red light",
    "a stopped vehicle blocks my lane"), 0.5 more when its facts match too (red, the trailer); 0 without a
    decision sentence or without a reference cue. The paper's rewards do not score the reasoning, and the demo's
    4.4 M-parameter model drifts to one stock cue under them (docs/EXPERIMENTS.md, "A cue term in the GRPO reward")."""
    out = np.zeros(len(samples))
    for i, (p, ref) in enumerate(zip(_as_parsed(parsed), reference_decisions(samples))):
        got = parse_decision(p.think) if ref is not None and p.think else None
        if got is not None and got[0][0] == ref[0][0]:
            out[i] = 1.0 if got[0] == ref[0] else 0.5
    return out


def facts_reward(parsed: Sequence[Parsed | str], samples: Sequence[PlanningSample]) -> np.ndarray:
    """[B] in [0, 1]: the share of the reference fact line's clauses ("Light: red, 25 to 50 m ahead.", ...) that
    the reasoning opens with, each in its place (`data.cot.parse_fact_line`); 0 without reasoning or without a
    reference fact line. A clause inserted or dropped shifts the ones after it, so the term also holds the line's
    form, which no other reward reads (docs/EXPERIMENTS.md, "A facts term in the GRPO reward")."""
    out = np.zeros(len(samples))
    for i, (p, s) in enumerate(zip(_as_parsed(parsed), samples)):
        ref = parse_fact_line(s.cot.get("short", ""))
        if ref and p.think:
            got = parse_fact_line(p.think)
            out[i] = sum(a == b for a, b in zip(got, ref)) / len(ref)
    return out


def mode_reward(parsed: Sequence[Parsed | str], samples: Sequence[PlanningSample]) -> np.ndarray:
    """[B] in {0, 1}: 1 when the reasoning's mode (`cot_mode_of`) is the one the fast-and-slow split gave the
    sample (`cot_mode`, from the no-CoT model's error), 0 otherwise and for samples without one. Sampled long CoTs
    score lower than short ones on every other reward, even in the scenes the split calls hard, so plain GRPO turns
    the fast-and-slow model into a short-CoT one. At weight 1 this term kept the long CoTs (43 of 200 val CoTs, 46 at
    the start) but not the plan (L2 1.09 -> 1.21 m; docs/EXPERIMENTS.md, "Smaller batches, and GRPO from a better
    start"). The demo's answer is the GRPO recipe's `stratify_cot_mode` instead (docs/EXPERIMENTS.md, "Why GRPO lost")."""
    out = np.zeros(len(samples))
    for i, (p, s) in enumerate(zip(_as_parsed(parsed), samples)):
        if s.cot_mode is not None and cot_mode_of(p.think) == s.cot_mode:
            out[i] = 1.0
    return out


@dataclass
class RewardConfig:
    """Which components enter the GRPO reward and with what weight. Defaults: the paper's T+F+R+M, weight 1, and the
    collision term off."""

    trajectory: bool = True  # T: 2e^{-d}/(1+e^{-d}) (shape "paper")
    format: bool = True  # F: exact <think></think><trajectory></trajectory> structure
    repetition: bool = True  # R: penalty in [-1, 0] on repeated reasoning
    meta_action: bool = True  # M: 0.5 lateral + 0.5 longitudinal
    collision: bool = False  # C (not the paper's): -1 when the plan hits an agent the GT does not
    cue: bool = False  # (not the paper's): 0.5 right cue family + 0.5 right facts in the decision sentence
    facts: bool = False  # (not the paper's): share of the reference fact line's clauses stated, each in its place
    mode: bool = False  # (not the paper's): 1 when the CoT's mode (long / short) is the sample's fast-and-slow one
    w_trajectory: float = 1.0  # weight of T in the total
    w_format: float = 1.0  # weight of F in the total
    w_repetition: float = 1.0  # weight of R in the total
    w_meta_action: float = 1.0  # weight of M in the total
    w_collision: float = 1.0  # weight of C in the total
    w_cue: float = 1.0  # weight of the cue term in the total
    w_facts: float = 1.0  # weight of the facts term in the total
    w_mode: float = 1.0  # weight of the mode term in the total
    distance: str = "stacked"  # 'stacked' (paper) | 'mean' (per-waypoint mean)
    shape: str = "paper"  # T as a function of d: 'paper' 2e^{-d}/(1+e^{-d}) | 'linear' 1 - min(d, 10)/2 (not the paper's)
    require_think: bool = True  # False for no-CoT models: format wants the trajectory alone
    repetition_ngram: int = REPETITION_NGRAM  # n of the repeated-n-gram term

    def __post_init__(self) -> None:
        if self.distance not in DISTANCES:
            raise ValueError(f"reward config: distance {self.distance!r} is not one of {list(DISTANCES)}")
        if self.shape not in SHAPES:
            raise ValueError(f"reward config: shape {self.shape!r} is not one of {list(SHAPES)}")
        if self.repetition_ngram < 1:
            raise ValueError(f"reward config: repetition_ngram must be >= 1, got {self.repetition_ngram}")
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name.startswith("w_") and not (isinstance(v, (int, float)) and math.isfinite(v)):
                raise ValueError(f"reward config: {f.name} must be a finite number, got {v}")

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RewardConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"reward config: unknown key(s) {unknown}; known: {sorted(known)}")
        return cls(**d)

    def weights(self) -> dict[str, float]:
        """Weight per component, 0 where disabled."""
        return {c: float(getattr(self, f"w_{c}")) if getattr(self, c) else 0.0 for c in COMPONENTS}


# The paper's ablation rows as configurations.
ABLATIONS = {
    "T&F": RewardConfig(repetition=False, meta_action=False),
    "T&F+R": RewardConfig(meta_action=False),
    "T&F+R+M": RewardConfig(),
}


def compute_rewards(
    texts: Sequence[str | Parsed], samples: Sequence[PlanningSample], cfg: RewardConfig | None = None
) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """-> (total [B], {component: [B]}). The paper's four are always computed (for logging; disabled ones weigh 0);
    the collision, cue, facts and mode terms only when enabled (the collision test runs again; the cue and facts
    terms need a reference CoT, the mode term the fast-and-slow split)."""
    cfg = cfg or RewardConfig()
    if len(texts) != len(samples):
        raise ValueError(f"compute_rewards: {len(texts)} completions but {len(samples)} samples")
    parsed = _as_parsed(texts)
    comps = {
        "trajectory": trajectory_reward(parsed, samples, cfg.distance, cfg.shape),
        "format": format_reward(parsed, cfg.require_think),
        "repetition": repetition_penalty(parsed, cfg.repetition_ngram),
        "meta_action": meta_action_reward(parsed, samples),
    }
    if cfg.collision:
        comps["collision"] = collision_penalty(parsed, samples)
    if cfg.cue:
        comps["cue"] = cue_reward(parsed, samples)
    if cfg.facts:
        comps["facts"] = facts_reward(parsed, samples)
    if cfg.mode:
        comps["mode"] = mode_reward(parsed, samples)
    total = np.zeros(len(samples))
    for c, w in cfg.weights().items():
        if w:
            total = total + w * comps[c]
    return total, comps
