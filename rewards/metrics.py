"""Open-loop planning metrics: L2 (m) and collision rate (%) at 1 s / 2 s / 3 s and their Avg.

Protocols (REFERENCE.md section 3):
  stp3   the value at horizon k is the mean of the per-step values over steps 1..k (ST-P3 `evaluate.py`, VAD);
         collision against vehicles and humans.
  uniad  the value at step k itself (UniAD); collision against vehicles only.
Per step t, a value is a mean over the samples whose GT step t is valid (`future_mask`) and whose prediction parsed:
  L2_t  = sum_b |pred_bt - gt_bt| / n_t
  Col_t = 100 * sum_b [pred box at t hits an agent and the GT box at t does not] / n_t
Prediction failures are excluded from every n_t and reported by the caller as a count (see rewards/README.md).

Collision modes:
  grid     the ST-P3 rule on the 0.5 m BEV grid (`rewards.raster`): the unrotated ego box rasterised once, shifted per
           waypoint with int truncation and clipping, agent boxes rasterised as cv2.fillPoly does.
  polygon  exact shapely intersection of rotated boxes; the ego box heads along the waypoint delta (kept from the
           previous step while the ego moves less than HEADING_MIN_STEP), its centre 0.5 m ahead along that heading.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import shapely

from data.schema import HUMAN_CATEGORIES, N_FUTURE, VEHICLE_CATEGORIES, PlanningSample

from .raster import (
    BX,
    EGO_FORWARD_OFFSET,
    EGO_LENGTH,
    EGO_WIDTH,
    GRID_RES,
    agent_polygon_cells,
    box_corners,
    covers,
    shift_ego_cells,
)

PROTOCOLS = ("stp3", "uniad")
COLLISION_MODES = ("grid", "polygon")
HORIZONS = (("1s", 2), ("2s", 4), ("3s", 6))  # column -> number of 0.5 s steps
HEADING_MIN_STEP = 0.1  # m; below this the delta's direction is noise, so the previous heading is kept
_CHUNK = 16384  # candidate (sample, agent, step) triples tested at once; bounds the [K, 32, 4] temporaries


def protocol_categories(protocol: str) -> tuple[str, ...]:
    if protocol not in PROTOCOLS:
        raise ValueError(f"protocol {protocol!r} is not one of {list(PROTOCOLS)}")
    return VEHICLE_CATEGORIES + HUMAN_CATEGORIES if protocol == "stp3" else VEHICLE_CATEGORIES


def gt_arrays(samples: Sequence[PlanningSample]) -> tuple[np.ndarray, np.ndarray]:
    """-> (future [B, 6, 2] float64, mask [B, 6] bool)."""
    fut = np.array([s.future for s in samples], dtype=np.float64).reshape(len(samples), N_FUTURE, 2)
    mask = np.array([s.future_mask for s in samples], dtype=bool).reshape(len(samples), N_FUTURE)
    return fut, mask


def agent_arrays(samples: Sequence[PlanningSample], categories: Sequence[str]) -> tuple[np.ndarray, np.ndarray]:
    """Agents of `categories`, padded per sample -> (boxes [B, A, 6, 5] = x, y, yaw, length, width; present [B, A, 6])."""
    cats = set(categories)
    nan3 = (np.nan, np.nan, np.nan)
    rows: list = []  # one [6, 3] future per kept agent, flattened at the end (one np.array call, not 120k)
    sizes: list = []
    owner: list[int] = []
    slot: list[int] = []
    for b, s in enumerate(samples):
        k = 0
        for a in s.agents:
            if a.category not in cats:
                continue
            rows.extend(nan3 if f is None else f for f in a.future)
            sizes.append(a.size)
            owner.append(b)
            slot.append(k)
            k += 1
    n_a = max(slot, default=-1) + 1
    boxes = np.full((len(samples), n_a, N_FUTURE, 5), np.nan)
    if owner:
        fut = np.array(rows, dtype=np.float64).reshape(-1, N_FUTURE, 3)
        size = np.array(sizes, dtype=np.float64).reshape(-1, 1, 2)
        boxes[owner, slot, :, :3] = fut
        boxes[owner, slot, :, 3:] = size
    present = np.isfinite(boxes).all(-1)
    return boxes, present


def grid_collisions(traj: np.ndarray, boxes: np.ndarray, present: np.ndarray) -> np.ndarray:
    """ST-P3 box collision. traj [B, 6, 2], boxes [B, A, 6, 5], present [B, A, 6] -> [B, 6] bool."""
    cells = shift_ego_cells(traj)  # [B, 6, 32, 2] (row, col)
    lo, hi = cells.min(-2)[:, None], cells.max(-2)[:, None]  # [B, 1, 6, 2] the (clipped) ego cell bounds
    # Coarse filter on each box's analytic extent, one cell wider than its rounded corners can reach, so that only
    # the few boxes near the ego box get corners, rounding and the exact cv2 cell test.
    x, y, yaw, length, width = (boxes[..., k] for k in range(5))  # [B, A, 6]; NaN where absent
    c, s = np.abs(np.cos(yaw)), np.abs(np.sin(yaw))
    ext = np.stack([c * length + s * width, s * length + c * width], -1) / (2 * GRID_RES)  # [B, A, 6, 2] cells
    centre = (np.stack([x, y], -1) - BX) / GRID_RES + 0.5
    cand = present & ((centre - ext - 1 <= hi) & (centre + ext + 1 >= lo)).all(-1)  # [B, A, 6]
    bi, ai, ti = np.nonzero(cand)
    hit = np.zeros(traj.shape[:2], dtype=bool)
    for k in range(0, len(bi), _CHUNK):
        b, a, t = bi[k : k + _CHUNK], ai[k : k + _CHUNK], ti[k : k + _CHUNK]
        q = agent_polygon_cells(box_corners(*(boxes[b, a, t, j] for j in range(5))))  # [K, 4, 2] (row, col)
        ego = cells[b, t]  # [K, 32, 2]
        # cv2 image coordinates: x = column, y = row.
        any_cell = covers(ego[..., 1], ego[..., 0], q[..., 1], q[..., 0]).any(-1)  # [K]
        np.logical_or.at(hit, (b, t), any_cell)
    return hit


def ego_headings(traj: np.ndarray) -> np.ndarray:
    """traj [B, 6, 2] -> yaw [B, 6] from the waypoint deltas (start: the origin, heading 0 = forward)."""
    prev_pt = np.zeros(traj.shape[:1] + (2,))
    yaw = np.zeros(traj.shape[:2])
    prev_yaw = np.zeros(traj.shape[:1])
    for t in range(traj.shape[1]):  # 6 steps; each vectorised over the batch
        d = traj[:, t] - prev_pt
        moved = np.hypot(d[:, 0], d[:, 1]) >= HEADING_MIN_STEP
        prev_yaw = np.where(moved, np.arctan2(d[:, 1], d[:, 0]), prev_yaw)
        yaw[:, t] = prev_yaw
        prev_pt = np.where(moved[:, None], traj[:, t], prev_pt)
    return yaw


def polygon_collisions(traj: np.ndarray, boxes: np.ndarray, present: np.ndarray) -> np.ndarray:
    """Exact rotated-box intersection. traj [B, 6, 2], boxes [B, A, 6, 5], present [B, A, 6] -> [B, 6] bool."""
    yaw = ego_headings(traj)  # [B, 6]
    cx = traj[..., 0] + EGO_FORWARD_OFFSET * np.cos(yaw)
    cy = traj[..., 1] + EGO_FORWARD_OFFSET * np.sin(yaw)
    ego = box_corners(cx, cy, yaw, np.full_like(cx, EGO_LENGTH), np.full_like(cx, EGO_WIDTH))  # [B, 6, 4, 2]
    b0 = np.where(present[..., None], boxes, 0.0)
    reach = np.hypot(EGO_LENGTH, EGO_WIDTH) / 2 + np.hypot(b0[..., 3], b0[..., 4]) / 2  # [B, A, 6]
    dist = np.hypot(b0[..., 0] - cx[:, None], b0[..., 1] - cy[:, None])
    bi, ai, ti = np.nonzero(present & (dist <= reach))
    hit = np.zeros(traj.shape[:2], dtype=bool)
    if len(bi):
        agent = box_corners(*(b0[bi, ai, ti, k] for k in range(5)))  # [K, 4, 2]
        touch = shapely.intersects(shapely.polygons(ego[bi, ti]), shapely.polygons(agent))
        np.logical_or.at(hit, (bi, ti), touch)
    return hit


def horizon_values(per_step: np.ndarray, protocol: str) -> dict[str, np.ndarray]:
    """per_step [R, 6] (nan where no sample counted) -> {1s, 2s, 3s, avg: [R]}: under stp3 the mean of the counted
    steps up to the horizon, under uniad the horizon's own step; nan where none counted, and avg nan unless all
    three are finite. R rows at once (a bootstrap's resamples)."""
    out: dict[str, np.ndarray] = {}
    for name, k in HORIZONS:
        vals = per_step[:, :k] if protocol == "stp3" else per_step[:, k - 1 : k]  # [R, k] or [R, 1]
        finite = np.isfinite(vals)
        n = finite.sum(1)
        with np.errstate(invalid="ignore", divide="ignore"):
            out[name] = np.where(n > 0, np.where(finite, vals, 0.0).sum(1) / n, np.nan)
    out["avg"] = np.mean([out[n] for n, _ in HORIZONS], axis=0)  # nan if any is
    return out


def _reduce(per_step: np.ndarray, protocol: str) -> dict[str, float | None]:
    """per_step [6] (nan where no sample counted) -> {1s, 2s, 3s, avg}; None where nothing was counted."""
    return {k: float(v[0]) if np.isfinite(v[0]) else None for k, v in horizon_values(per_step[None], protocol).items()}


def step_collisions(pred: np.ndarray, samples: Sequence[PlanningSample], protocol: str = "stp3",
                    collision: str = "grid", gt: np.ndarray | None = None) -> np.ndarray:
    """pred [B, 6, 2] (finite) -> [B, 6] bool: the ego box at step t overlaps an agent of the protocol's categories
    while the GT ego box at t does not (a step where the GT already overlaps an agent cannot count). The future
    mask is not applied."""
    if collision not in COLLISION_MODES:
        raise ValueError(f"collision mode {collision!r} is not one of {list(COLLISION_MODES)}")
    gt = gt_arrays(samples)[0] if gt is None else gt
    boxes, present = agent_arrays(samples, protocol_categories(protocol))
    collide = grid_collisions if collision == "grid" else polygon_collisions
    return collide(pred, boxes, present) & ~collide(gt, boxes, present)


def sample_steps(
    pred: np.ndarray,
    pred_ok: np.ndarray,
    samples: Sequence[PlanningSample],
    protocol: str = "stp3",
    collision: str = "grid",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """What `planning_metrics` averages, per sample and step: (l2 [B, 6] m, col [B, 6] bool, counted [B, 6] bool).
    A step counts where its GT is valid and the sample's prediction parsed; l2 and col are 0 / False elsewhere."""
    pred = np.asarray(pred, dtype=np.float64).reshape(len(samples), N_FUTURE, 2)
    pred_ok = np.asarray(pred_ok, dtype=bool).reshape(len(samples))
    gt, mask = gt_arrays(samples)
    counted = mask & pred_ok[:, None]  # [B, 6]
    pred = np.where(pred_ok[:, None, None], pred, gt)  # failed rows are never counted; keep them finite
    l2 = np.hypot(*(pred - gt).transpose(2, 0, 1))  # [B, 6]
    col = step_collisions(pred, samples, protocol, collision, gt)
    return l2 * counted, col & counted, counted


def planning_metrics(
    pred: np.ndarray,
    pred_ok: np.ndarray,
    samples: Sequence[PlanningSample],
    protocol: str = "stp3",
    collision: str = "grid",
) -> dict:
    """pred [B, 6, 2] (ego frame, m), pred_ok [B] bool (False: the prediction failed; excluded, counted).

    -> {"l2": {1s, 2s, 3s, avg} m, "collision": {...} %, "l2_per_step": [6], "collision_per_step": [6],
        "counted_per_step": [6] ints, "failures": int}
    """
    l2, col, counted = sample_steps(pred, pred_ok, samples, protocol, collision)
    n_t = counted.sum(0)  # [6]
    with np.errstate(invalid="ignore", divide="ignore"):
        l2_t = np.where(n_t > 0, l2.sum(0) / n_t, np.nan)
        col_t = np.where(n_t > 0, 100.0 * col.sum(0) / n_t, np.nan)
    return {
        "l2": _reduce(l2_t, protocol),
        "collision": _reduce(col_t, protocol),
        "l2_per_step": [None if not np.isfinite(v) else float(v) for v in l2_t],
        "collision_per_step": [None if not np.isfinite(v) else float(v) for v in col_t],
        "counted_per_step": [int(v) for v in n_t],
        "failures": int((~np.asarray(pred_ok, dtype=bool)).sum()),
    }
