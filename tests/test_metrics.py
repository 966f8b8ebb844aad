"""Planning metrics against hand-computed cases and a literal (slow) port of ST-P3's collision loop."""

from __future__ import annotations

import numpy as np
import pytest
from test_rewards_helpers import agent, sample

from rewards.metrics import agent_arrays, ego_headings, grid_collisions, planning_metrics, polygon_collisions
from rewards.raster import BX, GRID_N, GRID_RES, agent_polygon_cells, box_corners, rasterise

ORIGIN = [(0.0, 0.0)] * 6
FAR_RIGHT = [(0.0, -10.0)] * 6  # a GT ego box 20 cells to the right of everything below


def collide(traj, agents, mode="grid", cats=("car", "pedestrian")):
    s = sample(future=traj, agents=agents)
    boxes, present = agent_arrays([s], cats)
    fn = grid_collisions if mode == "grid" else polygon_collisions
    return fn(np.array([traj], dtype=float), boxes, present)[0]


# The ego cells at the origin are rows 97..104 (x -1.25 .. 2.25 m) and columns 98..101 (y -0.75 .. 0.75 m).
# A car with x in [2, 5], y in [0.5, 2.5] has corner cells round(2p + 100) = rows 104..110, columns 101..105:
# it shares exactly one cell, (104, 101), with the ego box -- it clips the ego box's front-left corner.
CLIP = (3.5, 1.5, 0.0)
CLIP_ONE_CELL_FURTHER = (4.0, 1.5, 0.0)  # rows 105..111: no shared cell, though the boxes overlap by 4.2 cm


def test_box_that_clips_a_corner_cell():
    car = agent("car", 3.0, 2.0, {1: CLIP})
    assert collide(ORIGIN, [car]).tolist() == [False, True, False, False, False, False]
    assert collide(ORIGIN, [car], "polygon").tolist() == [False, True, False, False, False, False]
    far = agent("car", 3.0, 2.0, {1: CLIP_ONE_CELL_FURTHER})
    assert not collide(ORIGIN, [far]).any()
    # The true boxes still overlap (ego front 2.542 m > car rear 2.5 m): only the exact polygon mode sees it.
    assert collide(ORIGIN, [far], "polygon").tolist() == [False, True, False, False, False, False]


def test_waypoint_shift_truncates():
    far = agent("car", 3.0, 2.0, {t: CLIP_ONE_CELL_FURTHER for t in range(6)})
    # x / 0.5 = 0.98 truncates to 0 cells; 1.0 shifts a whole cell forward, onto row 105.
    traj = [(0.49, 0.0), (0.5, 0.0), (-0.01, 0.0), (0.99, 0.0), (1.0, 0.0), (0.5, -0.26)]
    # (0.5, -0.26): y / 0.5 = -0.52 truncates to -0.52 + cols -> 97.48.. -> columns 97..100, off column 101.
    assert collide(traj, [far]).tolist() == [False, True, False, True, True, False]


def test_clipping_to_the_grid_border():
    # An agent in the last grid row; ego waypoints 60 m ahead clip every ego cell onto row 199.
    wall = agent("bus", 2.0, 4.0, {0: (49.5, 0.0, 0.0)})  # rows round(2*48.5+100)=197 .. 199
    assert collide([(60.0, 0.0)] + ORIGIN[1:], [wall], cats=("bus",)).tolist() == [True] + [False] * 5
    assert not collide([(60.0, 0.0)] + ORIGIN[1:], [wall], "polygon", cats=("bus",)).any()  # really 10 m apart


def test_categories_and_absent_steps():
    ped = agent("pedestrian", 0.8, 0.8, {2: (1.0, 0.0, 0.0)})
    cone = agent("traffic_cone", 0.8, 0.8, {3: (1.0, 0.0, 0.0)})
    assert collide(ORIGIN, [ped, cone]).tolist() == [False, False, True, False, False, False]
    assert not collide(ORIGIN, [ped, cone], cats=("car",)).any()


def _rate_samples():
    """Per-step collisions worked out by hand for the test below (pred always at the origin)."""
    s1 = sample("s1", future=FAR_RIGHT, agents=[
        agent("car", 3.0, 2.0, {1: CLIP}, "clip"),
        agent("pedestrian", 0.8, 0.8, {4: (1.0, 0.0, 0.0)}, "ped"),
    ])
    # s2: at step 3 the GT box (also at the origin) sits on the agent, so the predicted hit must not count.
    s2 = sample("s2", future=ORIGIN[:5] + [(0.0, -10.0)], agents=[
        agent("car", 4.0, 2.0, {3: (1.0, 0.0, 0.0), 5: (1.0, 0.0, 0.0)}, "both"),
    ])
    return [s1, s2]


def test_rates_stp3_and_uniad_by_hand():
    samples = _rate_samples()
    pred = np.zeros((2, 6, 2))
    m = planning_metrics(pred, np.array([True, True]), samples, "stp3")
    # Per step over 2 samples: col = [0, 50, 0, 0, 50 (pedestrian), 50]; L2 = [5, 5, 5, 5, 5, 10].
    assert m["collision_per_step"] == [0.0, 50.0, 0.0, 0.0, 50.0, 50.0]
    assert m["collision"] == pytest.approx({"1s": 25.0, "2s": 12.5, "3s": 25.0, "avg": 62.5 / 3})
    assert m["l2"] == pytest.approx({"1s": 5.0, "2s": 5.0, "3s": 35 / 6, "avg": (10 + 35 / 6) / 3})
    u = planning_metrics(pred, np.array([True, True]), samples, "uniad")
    # Vehicles only: the pedestrian hit at step 5 goes; values at steps 2, 4, 6.
    assert u["collision_per_step"] == [0.0, 50.0, 0.0, 0.0, 0.0, 50.0]
    assert u["collision"] == pytest.approx({"1s": 50.0, "2s": 0.0, "3s": 50.0, "avg": 100 / 3})
    assert u["l2"] == pytest.approx({"1s": 5.0, "2s": 5.0, "3s": 10.0, "avg": 20 / 3})
    g = planning_metrics(pred, np.array([True, True]), samples, "stp3", "polygon")
    assert g["collision_per_step"] == [0.0, 50.0, 0.0, 0.0, 50.0, 50.0]


def test_masked_steps_and_failures_are_excluded_not_zeroed():
    samples = _rate_samples()
    samples[0].future_mask = [1, 0, 1, 1, 1, 1]  # s1's step-2 hit is not counted, nor its L2
    pred = np.zeros((3, 6, 2))
    bad = sample("bad", future=ORIGIN)
    m = planning_metrics(pred, np.array([True, True, False]), samples + [bad], "stp3")
    assert m["counted_per_step"] == [2, 1, 2, 2, 2, 2] and m["failures"] == 1
    assert m["collision_per_step"] == [0.0, 0.0, 0.0, 0.0, 50.0, 50.0]
    assert m["l2_per_step"] == [5.0, 0.0, 5.0, 5.0, 5.0, 10.0]
    empty = planning_metrics(np.zeros((1, 6, 2)), np.array([False]), [bad])
    assert empty["l2"] == {"1s": None, "2s": None, "3s": None, "avg": None}


def test_polygon_mode_rotates_the_ego_box():
    left = [(0.0, 1.0 * (t + 1)) for t in range(6)]  # driving due left: heading +90 degrees
    np.testing.assert_allclose(ego_headings(np.array([left]))[0], np.pi / 2)
    # At step 1 the rotated box spans x in [-0.925, 0.925]; the unrotated grid box reaches x = 2.54 m.
    car = agent("car", 2.0, 1.0, {0: (2.0, 1.5, 0.0)})  # x in [1, 3]
    assert collide(left, [car]).tolist()[0] is True
    assert collide(left, [car], "polygon").tolist()[0] is False
    still = np.array([[(0.05, 0.0), (0.06, 0.0), (0.0, 2.0), (0.0, 2.05), (-2.0, 2.0), (-2.0, 2.0)]])
    np.testing.assert_allclose(ego_headings(still)[0], [0, 0, np.pi / 2, np.pi / 2, np.pi, np.pi])


def _stp3_reference(traj, gt, agents_per_step):
    """A literal port of ST-P3 PlanningMetric.evaluate_single_coll / evaluate_coll for one sample, on full grids."""
    seg = np.zeros((6, GRID_N, GRID_N), dtype=bool)
    for t, boxes in enumerate(agents_per_step):
        for x, y, yaw, length, width in boxes:
            rc = agent_polygon_cells(box_corners(np.array(x), np.array(y), np.array(yaw), np.array(length),
                                                 np.array(width)))
            seg[t] |= rasterise(rc[:, 1], rc[:, 0])
    centres = BX + GRID_RES * np.arange(GRID_N)
    rr, cc = np.nonzero(((centres > -2.042 + 0.5) & (centres < 2.042 + 0.5))[:, None] & (np.abs(centres) < 0.925))
    rc = np.stack([rr, cc], -1)

    def single(tr):
        cells = tr[:, None, :] / GRID_RES + rc
        r = np.clip(cells[..., 0].astype(np.int32), 0, GRID_N - 1)
        c = np.clip(cells[..., 1].astype(np.int32), 0, GRID_N - 1)
        return np.array([seg[t, r[t], c[t]].any() for t in range(6)])

    return single(traj), single(gt)


def test_grid_collisions_match_a_literal_stp3_port():
    rng = np.random.default_rng(7)
    samples, preds, refs = [], [], []
    for i in range(40):
        gt = np.cumsum(rng.normal([2.0 + 8.0 * (i % 3 == 0), 0.0], [1.0, 0.6], (6, 2)), 0)  # some leave the grid
        pred = gt + rng.normal(0, 1.0, (6, 2))
        ags, per_step = [], [[] for _ in range(6)]
        for k in range(6):
            steps = {}
            for t in range(6):
                if rng.random() < 0.8:
                    p = (gt[t, 0] + rng.normal(0, 7), gt[t, 1] + rng.normal(0, 5), rng.uniform(-np.pi, np.pi))
                    steps[t] = p
            size = (rng.uniform(0.5, 6), rng.uniform(0.5, 2.5))
            ags.append(agent("car", *size, steps, f"a{k}"))
            for t, p in steps.items():
                per_step[t].append((*p, *size))
        samples.append(sample(f"s{i}", future=gt.tolist(), agents=ags))
        preds.append(pred)
        refs.append(_stp3_reference(pred, gt, per_step))
    boxes, present = agent_arrays(samples, ("car",))
    got_pred = grid_collisions(np.array(preds), boxes, present)
    got_gt = grid_collisions(np.array([s.future for s in samples]), boxes, present)
    np.testing.assert_array_equal(got_pred, np.array([r[0] for r in refs]))
    np.testing.assert_array_equal(got_gt, np.array([r[1] for r in refs]))
    assert 0.1 < got_pred.mean() < 0.9 and 0.1 < got_gt.mean() < 0.9  # the scenes exercise both outcomes
    assert (np.array(preds)[..., 0] > 52).any()  # and the clipping to the grid border
