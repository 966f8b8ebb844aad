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
