"""Text-free baselines and the dataset statistics that show why the images matter.

`constant_velocity` is what a planner that copies the history would say; the synthetic world is built so that it is
clearly wrong whenever a visual cue (a light, a pedestrian, a blocked lane, a braking car, a bend) changes the plan.
"""

from __future__ import annotations

from collections import Counter
from typing import Sequence

import numpy as np

from .meta_action import derive_meta_action
from .schema import N_FUTURE, PlanningSample

HORIZONS = {"1s": 2, "2s": 4, "3s": 6}  # ST-P3 columns: steps used at 0.5 s per step


def constant_velocity(sample: PlanningSample) -> list[list[float]]:
    """6 x [x, y]: the last history displacement (-0.5 s -> now, the origin) repeated every 0.5 s."""
    hx, hy = sample.ego_history[-1]
    return [[-hx * k, -hy * k] for k in range(1, N_FUTURE + 1)]


def l2_stp3(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray) -> dict[str, float]:
    """ST-P3 L2: per horizon, the mean over samples of the mean error over valid steps up to it; plus 'avg'.

    pred, gt: [N, 6, 2]; mask: [N, 6] of 0/1. A sample with no valid step up to a horizon is left out of it.
    """
    err = np.linalg.norm(np.asarray(pred, float) - np.asarray(gt, float), axis=-1)  # [N, 6]
    m = np.asarray(mask, float)
    out = {}
    for name, k in HORIZONS.items():
        valid = m[:, :k].sum(1)  # [N]
        per_sample = (err[:, :k] * m[:, :k]).sum(1) / np.maximum(valid, 1)
        out[name] = float(per_sample[valid > 0].mean()) if (valid > 0).any() else float("nan")
    out["avg"] = float(np.mean([out[k] for k in HORIZONS]))
    return out


def dataset_stats(samples: Sequence[PlanningSample], cues: Sequence[str], stp3_commands: Sequence[str]) -> dict:
    """Cue frequencies, meta-action mix, constant-velocity L2 and how often the cue changes the meta-action."""
    n = len(samples)
    if n == 0:
        return {"count": 0}
    cv = np.array([constant_velocity(s) for s in samples])
    gt = np.array([s.future for s in samples])
    mask = np.array([s.future_mask for s in samples])
    changed = sum(derive_meta_action(c) != s.meta_action for c, s in zip(cv.tolist(), samples))
    lat = Counter(s.meta_action["lateral"] for s in samples)
    lon = Counter(s.meta_action["longitudinal"] for s in samples)
    cue_count = Counter(cues)
    return {
        "count": n,
        "cues": {k: round(v / n, 4) for k, v in sorted(cue_count.items())},
        "not_free_road": round(sum(v for k, v in cue_count.items() if k != "free") / n, 4),
        "lateral": {k: round(v / n, 4) for k, v in sorted(lat.items())},
        "longitudinal": {k: round(v / n, 4) for k, v in sorted(lon.items())},
        "cv_l2": {k: round(v, 4) for k, v in l2_stp3(cv, gt, mask).items()},
        "cv_l2_avg_by_cue": {
            c: round(l2_stp3(cv[idx], gt[idx], mask[idx])["avg"], 4)
            for c in sorted(cue_count) for idx in [np.array([i for i, x in enumerate(cues) if x == c])]
        },
        "meta_action_differs_from_cv": round(changed / n, 4),
        "command_matches_stp3_rule": round(sum(s.command == c for s, c in zip(samples, stp3_commands)) / n, 4),
    }


# Least-squares planners: what the world affords a planner that reads the history, and one that also knows the
# reference facts (privileged: they come from the generator's fact line, which no model is given).
COMMANDS = ("FORWARD", "LEFT", "RIGHT")
FIT_SETS = {
    "history, ego state and command": (),
    "... + light, lead vehicle and road facts": ("Light", "Lead", "Road"),
    "... + all five facts (pedestrian and lane too)": ("Light", "Pedestrian", "Lead", "Lane", "Road"),
}


def reference_facts(sample: PlanningSample) -> dict[str, str] | None:
    """{clause: value} of the fact line that opens a synthetic sample's reference short CoT ("Light: red, 25 to 50 m
    ahead." -> {"Light": "red, 25 to 50 m ahead"}), or None when the sample has no such line (real data)."""
    from .cot import FACT_KEYS, parse_fact_line  # data.cot -> data.text -> this module

    pairs = parse_fact_line(sample.cot.get("short", ""))
    return dict(pairs) if tuple(k for k, _ in pairs) == FACT_KEYS else None


def _fit_features(s: PlanningSample, facts: dict[str, str], vocab: Sequence[tuple[str, str]]) -> np.ndarray:
    # [F]: an intercept, the ego state, the history, the command; then each known fact value's indicator, alone and
    # times the speed (a stop's distance scales with it), and the command times the speed
    v = float(s.ego_status.get("speed", 0.0))
    st = [1.0, v, float(s.ego_status.get("accel", 0.0)), float(s.ego_status.get("yaw_rate", 0.0))]
    cmd = np.array([s.command == c for c in COMMANDS], float)
    ind = np.array([facts.get(k) == val for k, val in vocab], float)
    return np.concatenate([st, np.asarray(s.ego_history, float).ravel(), cmd, cmd * v, ind, ind * v])


def linear_fit_plans(
    train: Sequence[PlanningSample], val: Sequence[PlanningSample], keys: Sequence[str], ridge: float = 1e-3
) -> dict[str, list[list[float]]] | None:
    """{val id: 6 x [x, y]} from a ridge least-squares map fitted on `train`, reading the history, the ego state, the
    command and the reference facts named in `keys`. None when a sample lacks the fact line (or `train` is empty)."""
    facts = [reference_facts(s) for s in (*train, *val)]
    if not train or any(f is None for f in facts):
        return None
    ft, fv = facts[: len(train)], facts[len(train):]
    vocab = sorted({(k, f[k]) for f in ft for k in keys})
    x = np.stack([_fit_features(s, f, vocab) for s, f in zip(train, ft)])  # [N, F]
    y = np.stack([np.asarray(s.future, float).ravel() for s in train])  # [N, 12]
    m = np.repeat(np.asarray([s.future_mask for s in train], float), 2, axis=1)  # [N, 12]: masked steps weigh 0
    w = np.zeros((x.shape[1], y.shape[1]))
    for j in range(y.shape[1]):  # one weighted ridge solve per output coordinate
        xw = x * m[:, j : j + 1]
        w[:, j] = np.linalg.solve(xw.T @ x + ridge * np.eye(x.shape[1]), xw.T @ y[:, j])
    pred = np.stack([_fit_features(s, f, vocab) for s, f in zip(val, fv)]) @ w  # [M, 12]
    return {s.id: p.reshape(N_FUTURE, 2).round(3).tolist() for s, p in zip(val, pred)}
