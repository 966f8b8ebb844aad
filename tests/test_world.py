"""The synthetic world: geometry and IDM against hand values, and properties over many expert plans."""

import copy
import math

import numpy as np
import pytest
import shapely
from shapely.geometry import Polygon

from data.baselines import constant_velocity, dataset_stats, l2_stp3
from data.meta_action import derive_meta_action
from data.world import synth_sample
from data.world.geometry import box_corners, boxes_overlap, path_from_segments
from data.world.render import LIGHT_RGB, BEVCamera, FrontCamera
from data.world.scenario import EGO_LENGTH, EGO_WIDTH, KINDS
from data.world.sim import A_MAX, A_MIN, IDM_A, IDM_B, IDM_S0, IDM_T, KAPPA_MAX, idm_accel

N_PROPERTY = 360


@pytest.fixture(scope="module")
def samples():
    return [synth_sample(3, "train", i, cameras=()) for i in range(N_PROPERTY)]


def test_quarter_circle_ends_where_geometry_says():
    r = 10.0
    p = path_from_segments([(5.0, 0.0), (r * math.pi / 2, 1 / r), (5.0, 0.0)], s_start=-5.0)
    # starts 5 m behind the origin heading +x; the arc from (0, 0) ends at (r, r) heading +y
    x, y, yaw = (float(v) for v in p.pose(r * math.pi / 2))
    assert (x, y) == pytest.approx((r, r), abs=1e-6) and yaw == pytest.approx(math.pi / 2, abs=1e-9)
    assert float(p.pose(-5.0)[0]) == pytest.approx(-5.0)
    s, lat = p.project(np.array([r + 1.0]), np.array([r * 0.0 + r]))  # 1 m outside the arc end, on its right
    assert float(s[0]) == pytest.approx(r * math.pi / 2, abs=0.3) and float(lat[0]) == pytest.approx(-1.0, abs=0.05)


def test_box_overlap_matches_shapely():
    rng = np.random.default_rng(0)
    n = 400
    a = box_corners(rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), 4.0, 2.0)
    b = box_corners(rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), rng.uniform(-3, 3, n), 1.0, 0.6)
    ours = boxes_overlap(a, b)
    ref = np.array([Polygon(p).intersects(Polygon(q)) for p, q in zip(a, b)])
    assert ours.tolist() == ref.tolist() and 0.1 < ours.mean() < 0.9


def test_idm_hand_values():
    assert idm_accel(10.0, 10.0, []) == pytest.approx(0.0)
    assert idm_accel(0.0, 10.0, []) == pytest.approx(IDM_A)
    assert idm_accel(5.0, 10.0, []) == pytest.approx(IDM_A * (1 - 0.5**4))
    # standing obstacle 30 m ahead at 10 m/s: s* = 2.5 + 12 + 100 / (2 sqrt(4.5)) = 38.07 m > 30 m -> brake
    s_star = IDM_S0 + 10 * IDM_T + 10 * 10 / (2 * math.sqrt(IDM_A * IDM_B))
    assert s_star == pytest.approx(38.0702, abs=1e-4)
    assert idm_accel(10.0, 12.0, [(30.0, 10.0, IDM_S0)]) == pytest.approx(1.8 * (1 - (10 / 12) ** 4 - (s_star / 30) ** 2))
    assert idm_accel(10.0, 12.0, [(30.0, 10.0, IDM_S0)]) == pytest.approx(-1.96674, abs=1e-5)
    assert idm_accel(10.0, 12.0, [(1.0, 10.0, IDM_S0)]) == A_MIN
    # standing 2 m from a stop line (s0 = 1 m): wait rather than creep; 5 m away: pull up
    assert idm_accel(0.0, 10.0, [(2.0, 0.0, 1.0)]) == 0.0
    assert idm_accel(0.0, 10.0, [(5.0, 0.0, 1.0)]) == pytest.approx(IDM_A * (1 - (1.0 / 5.0) ** 2))


def _menger(p0, p1, p2) -> float:
    a, b, c = math.dist(p0, p1), math.dist(p1, p2), math.dist(p0, p2)
    cross = (p1[0] - p0[0]) * (p2[1] - p0[1]) - (p1[1] - p0[1]) * (p2[0] - p0[0])
    return 2 * abs(cross) / (a * b * c)


def test_expert_futures_are_feasible(samples):
    for ss in samples:
        s = ss.sample
        pts = [[0.0, 0.0]] + s.future
        v = [s.ego_status["speed"]] + [math.dist(pts[k], pts[k - 1]) / 0.5 for k in range(1, 7)]
        # window-averaged speeds differ by a weighted mean of the acceleration; 0.2 covers the 2-decimal rounding
        acc = [(v[1] - v[0]) / 0.25] + [(v[k] - v[k - 1]) / 0.5 for k in range(2, 7)]
        assert min(acc) >= A_MIN - 0.2 and max(acc) <= A_MAX + 0.2, (s.id, acc)
        chain = [s.ego_history[-1]] + pts
        for p0, p1, p2 in zip(chain, chain[1:], chain[2:]):
            if math.dist(p0, p1) > 1.5 and math.dist(p1, p2) > 1.5:
                assert _menger(p0, p1, p2) <= KAPPA_MAX + 0.03, (s.id, p0, p1, p2)
        assert s.meta_action == derive_meta_action(s.future, s.future_mask)
        assert s.future_mask == [1] * 6


def _ego_polygons(future):
    """ST-P3's upright box (centre 0.5 m ahead) and a box turned to the chord heading, at each future step."""
    pts = [(0.0, 0.0)] + [tuple(p) for p in future]
    out = []
    for k in range(1, 7):
        x, y = pts[k]
        nxt = pts[min(k + 1, 6)]
        prv = pts[k - 1]
        dx, dy = nxt[0] - prv[0], nxt[1] - prv[1]
        yaw = math.atan2(dy, dx) if math.hypot(dx, dy) > 0.2 else 0.0
        up = shapely.box(x + 0.5 - EGO_LENGTH / 2, y - EGO_WIDTH / 2, x + 0.5 + EGO_LENGTH / 2, y + EGO_WIDTH / 2)
        turned = Polygon(box_corners(np.array(x + 0.5 * math.cos(yaw)), np.array(y + 0.5 * math.sin(yaw)),
                                     np.array(yaw), EGO_LENGTH, EGO_WIDTH))
        out.append((up, turned))
    return out


def test_expert_never_overlaps_an_agent(samples):
    n_agents = 0
    for ss in samples:
        s = ss.sample
        ego = _ego_polygons(s.future)
        now = shapely.box(0.5 - EGO_LENGTH / 2, -EGO_WIDTH / 2, 0.5 + EGO_LENGTH / 2, EGO_WIDTH / 2)
        for a in s.agents:
            n_agents += 1
            length, width = a.size
            assert Polygon(box_corners(*(np.array(c) for c in a.pose), length, width)).intersects(now) is False
            for k, pose in enumerate(a.future):
                box = Polygon(box_corners(*(np.array(c) for c in pose), length, width))
                up, turned = ego[k]
                assert not box.intersects(up) and not box.intersects(turned), (s.id, a.id, k)
    assert n_agents > 2 * len(samples)


def test_agents_move_plausibly(samples):
    for ss in samples:
        for a in ss.sample.agents:
            track = [a.pose] + a.future
            assert all(p is not None for p in track)
            top = 2.0 if a.category == "pedestrian" else 18.0  # m/s: 16 m/s plus the outer-lane stretch in bends
            for p, q in zip(track, track[1:]):
                assert math.dist(p[:2], q[:2]) <= top * 0.5, (ss.sample.id, a.id)
                assert abs((q[2] - p[2] + math.pi) % (2 * math.pi) - math.pi) < 0.5


def test_history_agrees_with_ego_status(samples):
    for ss in samples:
        s = ss.sample
        v, a = s.ego_status["speed"], s.ego_status["accel"]
        if v - 0.5 * a <= 0:
            continue  # stood still within the last half second
        last = math.hypot(*s.ego_history[-1])
        assert last == pytest.approx(0.5 * v - 0.125 * a, abs=0.03), s.id
        assert s.ego_history[-1][0] < 0 or v < 0.05


def test_every_kind_and_cues_change_the_plan(samples):
    kinds = {ss.facts["kind"] for ss in samples}
    assert kinds == set(KINDS)
    stats = dataset_stats([ss.sample for ss in samples], [ss.facts["cue"] for ss in samples],
                          [ss.facts["stp3_command"] for ss in samples])
    # the world's point: copying the history is clearly wrong, yet free-road scenes are still there
    assert stats["meta_action_differs_from_cv"] > 0.45
    assert stats["cv_l2"]["avg"] > 0.8
    assert 0.05 < stats["cues"]["free"] < 0.25


def test_constant_velocity_and_l2_by_hand(samples):
    s = copy.deepcopy(samples[0].sample)
    s.ego_history = [[-4.0, 0.0], [-3.0, 0.0], [-2.0, -0.5], [-1.0, -0.25]]
    assert constant_velocity(s) == [[1.0 * k, 0.25 * k] for k in range(1, 7)]
    pred = np.zeros((2, 6, 2))
    gt = np.zeros((2, 6, 2))
    gt[0, :, 0] = [1, 2, 3, 4, 5, 6]  # errors 1..6 m
    mask = np.ones((2, 6))
    mask[1, 2:] = 0  # sample 1 has steps 1-2 only, both with error 0
    m = l2_stp3(pred, gt, mask)
    assert m["1s"] == pytest.approx((1.5 + 0) / 2)
    assert m["2s"] == pytest.approx((2.5 + 0) / 2)
    assert m["3s"] == pytest.approx((3.5 + 0) / 2)
    assert m["avg"] == pytest.approx((0.75 + 1.25 + 1.75) / 3)


def _pixels(png: bytes) -> np.ndarray:
    import io

    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"))


def test_cameras_show_the_light_and_are_deterministic():
    for i in range(40):
        ss = synth_sample(0, "val", i, kind="light", image_size=112)
        state = ss.facts["light"]["state"]
        if ss.facts["light"]["distance"] > 45:
            continue
        for cam in ("CAM_FRONT", "BEV"):
            img = _pixels(ss.images[cam])
            assert img.shape == (112, 112, 3)
            for name, rgb in LIGHT_RGB.items():
                hits = int((np.abs(img.astype(int) - rgb).sum(-1) < 30).sum())
                if name == state:
                    assert hits >= 12, (cam, state, hits)  # a blob a tiny ViT can read at 112 px
                elif name != "yellow":  # construction vehicles are yellow too
                    assert hits == 0, (cam, name, hits)
        again = synth_sample(0, "val", i, kind="light", image_size=112)
        assert again.images == ss.images
    bev = _pixels(BEVCamera(112).render(ss.world.scene, ss.world.brake_lights))
    assert tuple(bev[82, 56]) == (255, 255, 255)  # the ego box sits at a fixed pixel, x forward = up
    assert FrontCamera(64).render(ss.world.scene, ss.world.brake_lights)[:8] == b"\x89PNG\r\n\x1a\n"


def test_brake_lights_and_pedestrians_are_drawn():
    from data.world.render import BRAKE_RGB, COLORS

    def count(png, rgb):
        return int((np.abs(_pixels(png).astype(int) - rgb).sum(-1) < 30).sum())

    checked = hidden = 0
    for i in range(12):
        ss = synth_sample(1, "val", i, kind="lead_brake")
        if ss.facts["lead"]["distance"] < 30:
            checked += 1
            assert count(ss.images["CAM_FRONT"], BRAKE_RGB) >= 4 and count(ss.images["BEV"], BRAKE_RGB) >= 3
        free = synth_sample(1, "val", i, kind="free")
        if not any(free.world.brake_lights):
            assert count(free.images["CAM_FRONT"], BRAKE_RGB) + count(free.images["BEV"], BRAKE_RGB) == 0
        ped = synth_sample(1, "val", i, kind="pedestrian")
        front = count(ped.images["CAM_FRONT"], COLORS["pedestrian"])
        assert count(ped.images["BEV"], COLORS["pedestrian"]) >= 6  # BEV draws people over vehicles
        hidden += front < 6  # a bus in the next lane may hide them from the front camera, as in life
    assert checked >= 6 and hidden <= 2


def test_another_world_seed_names_its_samples():
    """Seed 0 keeps its ids (every saved dataset and prediction file); another seed's ids say the seed, so the
    predictions of one seed's val cannot be scored against another's by a matching id."""
    zero, one = synth_sample(0, "val", 3, cameras=()), synth_sample(1, "val", 3, cameras=("BEV",))
    assert zero.sample.id == zero.sample.scene == "synth-val-000003"
    assert one.sample.id == "synth-s1-val-000003" and one.sample.images[0]["path"] == "images/val/synth-s1-val-000003_BEV.png"
    assert one.sample.future != zero.sample.future
