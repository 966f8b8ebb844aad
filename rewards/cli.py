"""`drive-r1 score`: L2, collision and mean rewards of a predictions file against a planning-sample JSONL.

    drive-r1 score --data VAL.jsonl --predictions PRED.jsonl [--protocol stp3|uniad] [--collision grid|polygon]
                   [--json] [--against BASE.jsonl [--resamples N] [--seed S]]

PRED.jsonl has one object per line: {"id": ..., "text": "<raw model output>"} or {"id": ..., "trajectory": [[x, y]
x 6]}. Every sample in VAL is scored: one without a (parseable) prediction counts as a failure. A prediction id
that is not a sample of VAL (predictions of another split), and a PRED with no line at all, are errors; repeated
ids (the first line wins) are reported with their counts.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Mapping, Sequence, Union

import numpy as np

from data.args import non_negative_int, positive_int
from data.schema import N_FUTURE, PlanningSample, is_finite_number, iter_jsonl, read_samples

from .metrics import COLLISION_MODES, PROTOCOLS, planning_metrics
from .parse import MAX_ABS_COORD, Parsed, parse_output, points_array
from .rewards import RewardConfig, compute_rewards, trajectory_reward

Prediction = Union[str, Sequence[Sequence[float]]]  # raw text, or 6 (x, y) points


@dataclass
class IdReport:
    matched: int = 0
    unknown: list[str] = field(default_factory=list)  # ids in predictions but not in the data
    duplicate: list[str] = field(default_factory=list)  # ids seen again after their first line
    missing: list[str] = field(default_factory=list)  # data ids with no prediction

    def line(self) -> str:
        return (
            f"ids: matched {self.matched}, unknown {len(self.unknown)}, duplicate {len(self.duplicate)}, "
            f"missing {len(self.missing)} (missing ids count as failures)"
        )


def _check_points(v: Any, where: str) -> list[list[float]]:
    """A JSON `trajectory` field: N_FUTURE [x, y] pairs of finite numbers (an int too large for a float, such as a
    400-digit one, is not finite), else a one-line ValueError naming file:line."""
    ok = isinstance(v, list) and len(v) == N_FUTURE and all(
        isinstance(p, list) and len(p) == 2 and all(is_finite_number(c) for c in p) for p in v
    )
    if not ok:
        got = "an integer too large for a float" if _has_huge_int(v) else f"{v!r:.80}"
        raise ValueError(f"{where}: field 'trajectory': expected {N_FUTURE} [x, y] finite numbers, got {got}")
    return v


def _has_huge_int(v: Any) -> bool:
    """Whether a trajectory's [x, y] pairs hold an int that no float can hold (named so in the error)."""
    coords = [c for p in v if isinstance(p, list) for c in p] if isinstance(v, list) else []
    return any(isinstance(c, int) and not isinstance(c, bool) and not is_finite_number(c) for c in coords)


def read_predictions(path: str | Path) -> list[tuple[str, Prediction]]:
    """[(id, text or points)] in file order. A malformed line raises ValueError naming file:line and field; a
    file with no prediction at all (empty, or only blank lines) raises 'FILE: no predictions'."""
    out: list[tuple[str, Prediction]] = []
    for where, obj in iter_jsonl(path):
        if not isinstance(obj, dict):
            raise ValueError(f"{where}: expected a JSON object, got {type(obj).__name__}")
        if not isinstance(obj.get("id"), str):
            raise ValueError(f"{where}: field 'id': expected a string, got {obj.get('id')!r:.80}")
        has_text, has_traj = "text" in obj, "trajectory" in obj
        if has_text == has_traj:
            raise ValueError(f"{where}: expected exactly one of 'text' or 'trajectory'")
        if has_text and not isinstance(obj["text"], str):
            raise ValueError(f"{where}: field 'text': expected a string, got {type(obj['text']).__name__}")
        out.append((obj["id"], obj["text"] if has_text else _check_points(obj["trajectory"], where)))
    if not out:
        raise ValueError(f"{path}: no predictions")
    return out


def check_ids(rep: IdReport, n_predictions: int, predictions_path: str | Path, data_path: str | Path) -> None:
    """`drive-r1 score`'s id rule: every prediction id must be a sample of the data (ids of another split would
    be scored as all-missing), so an unknown id is a ValueError naming the predictions file and the first one.
    Repeated ids (the first line wins) and data ids without a prediction (failures) are allowed."""
    if not rep.unknown:
        return
    first = rep.unknown[0]
    if rep.matched == 0:
        raise ValueError(f"{predictions_path}: none of its {n_predictions} prediction ids is a sample id of "
                         f"{data_path} (first: {first!r}); predictions of another split?")
    k = len(rep.unknown)
    verb = "has an id that is" if k == 1 else "have ids that are"
    raise ValueError(f"{predictions_path}: {k} of its {n_predictions} predictions {verb} not a sample id of "
                     f"{data_path} (first: {first!r})")


def match_predictions(
    samples: Sequence[PlanningSample], predictions: Mapping[str, Prediction] | Iterable[tuple[str, Prediction]]
) -> tuple[list[Prediction | None], IdReport]:
    """Align predictions to samples -> ([prediction or None per sample], report). The first of repeated ids wins."""
    if isinstance(predictions, Mapping):
        items: Iterable = predictions.items()
    else:  # (id, prediction) pairs, or {"id", "text" | "trajectory"} dicts as in PRED.jsonl
        items = ((p["id"], p["text"] if "text" in p else p["trajectory"]) if isinstance(p, Mapping) else p
                 for p in predictions)
    known = {s.id for s in samples}
    first: dict[str, Prediction] = {}
    rep = IdReport()
    for pid, pred in items:
        if pid not in known:
            rep.unknown.append(pid)
        elif pid in first:
            rep.duplicate.append(pid)
        else:
            first[pid] = pred
    aligned = [first.get(s.id) for s in samples]
    rep.missing = [s.id for s, p in zip(samples, aligned) if p is None]
    rep.matched = len(samples) - len(rep.missing)
    return aligned, rep


def _points_prediction(sid: str, p: Prediction) -> Parsed:
    """A point-list prediction: a wrong shape is the caller's bug (ValueError); NaN / far-out values are failures
    with the parser's statuses, as they would be in text (an int too large for a float is non_finite, as its
    digits would be in text)."""
    try:
        pts = np.asarray(p, dtype=np.float64)
    except OverflowError:
        return Parsed(None, None, "non_finite")
    if pts.shape != (N_FUTURE, 2):
        raise ValueError(f"prediction for {sid!r}: expected {N_FUTURE} (x, y) points, got shape {pts.shape}")
    if not np.isfinite(pts).all():
        return Parsed(None, None, "non_finite")
    if np.abs(pts).max() > MAX_ABS_COORD:
        return Parsed(None, None, "out_of_range")
    return Parsed(None, pts, "ok")


def parse_aligned(
    samples: Sequence[PlanningSample], predictions: Mapping[str, Prediction] | Iterable[tuple[str, Prediction]]
) -> tuple[list[Parsed], bool]:
    """(one Parsed per sample: its prediction parsed (text) or checked (points), status "missing" where none;
    whether every prediction is text)."""
    aligned, _ = match_predictions(samples, predictions)
    parsed = [Parsed(None, None, "missing") if p is None else parse_output(p) if isinstance(p, str)
              else _points_prediction(s.id, p) for s, p in zip(samples, aligned)]
    return parsed, all(p is None or isinstance(p, str) for p in aligned)


def sample_rewards(
    parsed: Sequence[Parsed], samples: Sequence[PlanningSample], all_text: bool,
    reward_config: RewardConfig | None = None,
) -> dict[str, np.ndarray]:
    """{component: [B]} and "total" when every prediction is text; only "trajectory" when any is a point list,
    which has no text to score."""
    if all_text:
        total, comps = compute_rewards(parsed, samples, reward_config)
        return {**comps, "total": total}
    cfg = reward_config or RewardConfig()
    return {"trajectory": trajectory_reward(parsed, samples, cfg.distance, cfg.shape)}


def score_predictions(
    samples: Sequence[PlanningSample],
    predictions: Mapping[str, Prediction] | Iterable[tuple[str, Prediction]],
    protocol: str = "stp3",
    collision: str = "grid",
    reward_config: RewardConfig | None = None,
) -> dict:
    """The `--json` object: {protocol, n, parse_failures, l2{1s,2s,3s,avg}, collision{...} %, rewards{name: mean}}.

    n = len(samples); parse_failures counts samples whose prediction is missing or does not parse; those are left
    out of L2 and collision (every per-step denominator) and score 0 trajectory reward. `rewards` holds every
    reward component and `total` when all predictions are text, only `trajectory` when any is a point list.
    """
    parsed, all_text = parse_aligned(samples, predictions)
    pts, ok = points_array(parsed)
    m = planning_metrics(pts, ok, samples, protocol, collision)
    per_sample = sample_rewards(parsed, samples, all_text, reward_config)
    rewards = {k: float(v.mean()) if len(v) else 0.0 for k, v in per_sample.items()}
    return {
        "protocol": protocol,
        "n": len(samples),
        "parse_failures": int((~ok).sum()),
        "l2": m["l2"],
        "collision": m["collision"],
        "rewards": rewards,
    }


def _fmt(v: float | None) -> str:
    return "-" if v is None else f"{v:.2f}"


def markdown_table(result: dict, collision: str) -> str:
    """The paper's layout: L2 (m) 1s 2s 3s Avg | Collision (%) 1s 2s 3s Avg."""
    keys = ("1s", "2s", "3s", "avg")
    head = "| protocol | " + " | ".join(f"L2 {k} (m)" for k in keys) + " | " + " | ".join(
        f"Col. {k} (%)" for k in keys) + " |"
    row = f"| {result['protocol']} ({collision}) | " + " | ".join(_fmt(result["l2"][k]) for k in keys) + " | " + \
        " | ".join(_fmt(result["collision"][k]) for k in keys) + " |"
    n, fail = result["n"], result["parse_failures"]
    pct = 100.0 * fail / n if n else 0.0
    rewards = ", ".join(f"{k} {v:.4f}" for k, v in result["rewards"].items())
    return "\n".join([
        head, "|" + "---|" * 9, row, "",
        f"n = {n}; parse failures = {fail} ({pct:.2f}%), excluded from L2 and collision",
        f"mean rewards: {rewards}",
    ])


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 score", description=__doc__.split("\n")[0])
    ap.add_argument("--data", required=True, help="planning-sample JSONL (the GT)")
    ap.add_argument("--predictions", required=True, help="JSONL of {id, text} or {id, trajectory}")
    ap.add_argument("--against", metavar="A.jsonl",
                    help="a second predictions file of the same samples (the baseline): print both, the difference "
                         "and its 95%% paired-bootstrap interval (rewards/compare.py)")
    ap.add_argument("--resamples", type=positive_int, default=None,
                    help="with --against: bootstrap resamples, >= 1 (default 2000)")
    ap.add_argument("--seed", type=non_negative_int, default=0, help="with --against: the resampling seed (default 0)")
    ap.add_argument("--protocol", choices=PROTOCOLS, default="stp3",
                    help="L2 / collision protocol: stp3 (cumulative, the paper's; default) or uniad (per step)")
    ap.add_argument("--collision", choices=COLLISION_MODES, default="grid",
                    help="collision check: grid (ST-P3's 0.5 m occupancy raster; default) or polygon (exact boxes)")
    ap.add_argument("--no-think", action="store_true",
                    help="score the format reward as `drive-r1 eval` scores a no-CoT model: the trajectory block "
                         "alone (by default it needs <think>...</think> before the trajectory); with --against, "
                         "for both files")
    ap.add_argument("--json", action="store_true", help="print the result as one JSON object on the last line")
    args = ap.parse_args(argv)
    reward_config = RewardConfig(require_think=not args.no_think)
    if args.resamples is not None and not args.against:
        ap.error("--resamples goes with --against")
    samples = read_samples(args.data)
    preds = read_predictions(args.predictions)
    _, rep = match_predictions(samples, preds)
    check_ids(rep, len(preds), args.predictions, args.data)
    if args.against:
        return _compare(args, samples, preds, rep, reward_config)
    result = score_predictions(samples, preds, args.protocol, args.collision, reward_config)
    print(rep.line(), file=sys.stderr if args.json else sys.stdout)
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        print(markdown_table(result, args.collision))
    return 0


def _compare(args: argparse.Namespace, samples: list[PlanningSample], preds: list, rep: IdReport,
             reward_config: RewardConfig) -> int:
    from .compare import RESAMPLES, compare, comparison_table, sample_scores  # compare reads this module

    base = read_predictions(args.against)
    _, base_rep = match_predictions(samples, base)
    check_ids(base_rep, len(base), args.against, args.data)
    a = sample_scores(samples, base, args.protocol, args.collision, reward_config)
    b = sample_scores(samples, preds, args.protocol, args.collision, reward_config)
    result = compare(a, b, args.protocol, args.resamples or RESAMPLES, args.seed)
    out = sys.stderr if args.json else sys.stdout
    print(f"predictions {args.predictions}: {rep.line()}", file=out)
    print(f"against {args.against}: {base_rep.line()}", file=out)
    if args.json:
        print(json.dumps(result, allow_nan=False))
    else:
        print(comparison_table(result))
        print(f"\n{len(samples)} samples, {args.protocol} ({args.collision}); the interval is over the draw of "
              "samples only, not over training runs")
    return 0
