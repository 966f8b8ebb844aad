"""Two prediction files on the same samples, compared: `drive-r1 score --predictions B.jsonl --against A.jsonl`.

Every number of `drive-r1 score` (L2 and collision at 1 / 2 / 3 s and their Avg, each mean reward) for A and for B,
their difference B − A, and a 95 % interval for it from a paired bootstrap over the samples. Each resample draws
n of the n samples with replacement and recomputes both files' numbers on that same draw, so what the two share
(which scenes are hard) cancels out of the difference; that is what makes a 0.02 m change on 200 scenes
readable. The protocol's per-step values are ratios (a sample whose prediction failed drops out of its steps'
denominators), so each resample recomputes them from its sums instead of averaging per-sample scores.

    interval excludes 0  ->  the change is larger than the draw of scenes explains, at that level

It says nothing about the other source of spread, the training run's own draw (its seed, its thread count): two
runs of one recipe can differ by more than either's interval (docs/EXPERIMENTS.md, "Draws").
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

import numpy as np

from data.schema import PlanningSample

from .cli import parse_aligned, sample_rewards
from .metrics import horizon_values, sample_steps
from .parse import points_array
from .rewards import RewardConfig

RESAMPLES = 2000  # bootstrap resamples; the interval's ends move by about 0.1 standard error between seeds
LEVEL = 0.95


@dataclass
class SampleScores:
    """What the scores average, per sample: the planning steps and the reward components."""

    l2: np.ndarray  # [B, 6] m, 0 where the step is not counted
    col: np.ndarray  # [B, 6] bool, False where the step is not counted
    counted: np.ndarray  # [B, 6] bool: GT valid and the prediction parsed
    rewards: dict[str, np.ndarray]  # component (and "total" for text) -> [B]


def sample_scores(
    samples: Sequence[PlanningSample],
    predictions: Mapping | Iterable,
    protocol: str = "stp3",
    collision: str = "grid",
    reward_config: RewardConfig | None = None,
) -> SampleScores:
    """The per-sample terms of `score_predictions(samples, predictions, ...)`."""
    parsed, all_text = parse_aligned(samples, predictions)
    pts, ok = points_array(parsed)
    l2, col, counted = sample_steps(pts, ok, samples, protocol, collision)
    return SampleScores(l2, col, counted, sample_rewards(parsed, samples, all_text, reward_config))


def resample_counts(n: int, resamples: int, seed: int) -> np.ndarray:
    """[R, n] float64: how often each of n samples is drawn in each of R resamples of n with replacement."""
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, n, size=(resamples, n))  # [R, n]
    counts = np.zeros((resamples, n))
    np.add.at(counts, (np.arange(resamples)[:, None], idx), 1.0)
    return counts


def metric_values(s: SampleScores, weights: np.ndarray, protocol: str = "stp3") -> dict[str, np.ndarray]:
    """weights [R, B] (ones: the plain score; resample counts: a bootstrap) -> {metric: [R]}: l2_1s .. l2_avg (m),
    collision_1s .. collision_avg (%), reward_<component>. A metric with no counted step is nan."""
    n_t = weights @ s.counted  # [R, 6]
    with np.errstate(invalid="ignore", divide="ignore"):
        l2_t = np.where(n_t > 0, (weights @ s.l2) / n_t, np.nan)  # [R, 6]
        col_t = np.where(n_t > 0, 100.0 * (weights @ s.col) / n_t, np.nan)
    out = {f"l2_{k}": v for k, v in horizon_values(l2_t, protocol).items()}
    out.update({f"collision_{k}": v for k, v in horizon_values(col_t, protocol).items()})
    total = weights.sum(1)  # [R]
    out.update({f"reward_{k}": (weights @ v) / total for k, v in s.rewards.items()})
    return out


def contrast(
    terms: Sequence[tuple[float, SampleScores]], protocol: str = "stp3", resamples: int = RESAMPLES, seed: int = 0,
    level: float = LEVEL,
) -> dict[str, dict[str, float | None]]:
    """sum_i c_i * metric(S_i) over files scored on the same samples, for every metric all of them have:
    {metric: {value, lo, hi}}, the `level` percentile interval from one paired bootstrap (every file reweighted by
    the same resample). B − A is [(-1, A), (1, B)]; a difference of two grounding gaps is four terms."""
    n = len(terms[0][1].counted) if terms else 0
    if n == 0 or any(len(s.counted) != n for _, s in terms):
        raise ValueError(f"contrast: {[len(s.counted) for _, s in terms]} samples; every file must score the same "
                         "non-empty set of samples")
    if resamples < 1 or not 0.0 < level < 1.0:
        raise ValueError(f"contrast: resamples must be >= 1 and level in (0, 1), got {resamples}, {level}")
    counts = resample_counts(n, resamples, seed)
    point = [metric_values(s, np.ones((1, n)), protocol) for _, s in terms]
    draws = [metric_values(s, counts, protocol) for _, s in terms]
    tail = 100.0 * (1.0 - level) / 2.0
    out: dict[str, dict[str, float | None]] = {}
    for k in (k for k in point[0] if all(k in p for p in point)):
        value = sum(c * p[k][0] for (c, _), p in zip(terms, point))
        d = sum(c * dr[k] for (c, _), dr in zip(terms, draws))  # [R]
        d = d[np.isfinite(d)]
        lo, hi = np.percentile(d, [tail, 100.0 - tail]) if len(d) else (np.nan, np.nan)
        out[k] = {"value": _num(value), "lo": _num(lo), "hi": _num(hi)}
    return out


def compare(
    a: SampleScores, b: SampleScores, protocol: str = "stp3", resamples: int = RESAMPLES, seed: int = 0,
    level: float = LEVEL,
) -> dict[str, dict[str, float | None]]:
    """{metric: {against, predictions, diff, lo, hi}}: A's and B's value, B − A, and the paired bootstrap's
    `level` percentile interval for B − A (None where a value is undefined). Metrics are those both files have."""
    d = contrast([(-1.0, a), (1.0, b)], protocol, resamples, seed, level)
    ones = np.ones((1, len(a.counted)))
    va, vb = metric_values(a, ones, protocol), metric_values(b, ones, protocol)
    return {k: {"against": _num(va[k][0]), "predictions": _num(vb[k][0]), "diff": r["value"], "lo": r["lo"],
                "hi": r["hi"]} for k, r in d.items()}


def _num(v: float) -> float | None:
    return float(v) if np.isfinite(v) else None


def _cell(v: float | None, digits: int, sign: bool = False) -> str:
    return "-" if v is None else f"{v:+.{digits}f}" if sign else f"{v:.{digits}f}"


def comparison_table(result: dict[str, dict[str, float | None]], level: float = LEVEL) -> str:
    """Markdown: one row per metric, with whether the interval excludes 0."""
    head = f"| metric | against | predictions | difference | {100 * level:g} % interval | excludes 0 |"
    rows = [head, "|---|---|---|---|---|---|"]
    for k, r in result.items():
        digits = 4 if k.startswith("reward_") else 2
        lo, hi = r["lo"], r["hi"]
        sure = "-" if lo is None else "yes" if lo > 0 or hi < 0 else "no"
        interval = f"{_cell(lo, digits, True)} to {_cell(hi, digits, True)}"
        rows.append(f"| {k} | {_cell(r['against'], digits)} | {_cell(r['predictions'], digits)} | "
                    f"{_cell(r['diff'], digits, True)} | {interval} | {sure} |")
    return "\n".join(rows)
