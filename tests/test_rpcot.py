"""`data.rpcot`: RP-CoT drafted from a real sample's annotations (`drive-r1 data rp-cot`).

Hand-built scenes with hand-computed geometry, the drafts read back by every reader of a CoT (the fact line, the
decision sentence, the mode, the meta-action, format and repetition rewards), the drafted facts against the
synthetic world's own generator facts, and the command's output and errors."""

from __future__ import annotations

import json
import math
from collections import Counter

import numpy as np
import pytest
from PIL import Image

from data.cot import cot_mode_of, parse_decision, parse_fact_line
from data.meta_action import derive_meta_action
from data.rpcot import EGO_HALF_LENGTH, agent_motion, annotation_facts, draft, path_coords, path_polyline
from data.schema import Agent, PlanningSample, read_samples, write_jsonl
from data.text import format_target
from drive_r1.cli import main as cli
from rewards.parse import parse_output
from rewards.rewards import format_reward, meta_action_reward, repetition_score


def sample(future, agents=(), speed=None, command="FORWARD", sid="s0") -> PlanningSample:
    future = [list(map(float, p)) for p in future]
    v = speed if speed is not None else math.dist((0, 0), future[0]) / 0.5
    return PlanningSample(
        id=sid, scene="scene-x", images=[], ego_history=[[-4 * v * 0.5 + k * v * 0.5, 0.0] for k in range(4)],
        ego_status={"speed": v, "accel": 0.0, "yaw_rate": 0.0}, command=command, future=future,
        future_mask=[1] * 6, meta_action=derive_meta_action(future), agents=list(agents))


def straight(v, decel=0.0):
    """6 future points along x at speed v (m/s), slowing by `decel` m/s^2, never reversing."""
    pts, x, speed = [], 0.0, v
    for _ in range(6):
        nxt = max(speed - decel * 0.5, 0.0)
        x += 0.25 * (speed + nxt)
        speed = nxt
        pts.append([x, 0.0])
    return pts


def car(x, y, vx=0.0, ax=0.0, cid="car0", category="car", size=(4.5, 1.9)):
    """An agent at (x, y) heading +x with speed vx and acceleration ax, its 6 future boxes exact."""
    fut = [[x + vx * t + 0.5 * ax * t * t, y, 0.0] for t in np.arange(1, 7) * 0.5]
    return Agent(id=cid, category=category, size=list(size), pose=[x, y, 0.0], future=fut)


def test_path_coords_on_a_straight_and_a_bent_path():
    line = path_polyline(sample(straight(10)))  # 5 m a step: x = 5 ... 30, then on to x = 80
    assert line[-1].tolist() == pytest.approx([80.0, 0.0])
    assert path_coords(line, (20.0, 1.5)) == pytest.approx((20.0, 1.5))
    assert path_coords(line, (60.0, -2.0)) == pytest.approx((60.0, -2.0))  # on the straight extension
    assert path_coords(line, (-5.0, 0.5)) == pytest.approx((-5.0, 0.5))  # behind the ego: s < 0
    # a path that goes 10 m along x, then turns 90 degrees left: (10, 0) -> (10, 50)
    bent = sample([[2, 0], [4, 0], [6, 0], [8, 0], [10, 0], [10, 5]])
    line = path_polyline(bent)
    assert line[-1].tolist() == pytest.approx([10.0, 55.0])
    s, d = path_coords(line, (12.0, 20.0))  # 20 m up the second leg, 2 m to its right
    assert (s, d) == pytest.approx((30.0, -2.0))


def test_a_standing_ego_looks_straight_ahead():
    line = path_polyline(sample([[0, 0]] * 6, speed=0.0))
    assert line.shape == (2, 2) and np.allclose(line, [[0.0, 0.0], [50.0, 0.0]])


def test_agent_motion_by_hand():
    # at 10 m/s, losing 3 m/s^2 from t = 0: mean speeds 8.5 over [0, 1] s and 5.5 over [1, 2] s
    a = car(0.0, 0.0, vx=10.0, ax=-3.0)
    speed, accel = agent_motion(a.pose, a.future)
    assert speed == pytest.approx(10.0 - 3.0 * 0.25)  # mean over the first 0.5 s
    assert accel == pytest.approx(-3.0)
    fut = list(a.future)
    fut[1] = None  # a box missing in the second keyframe: no acceleration, the speed is still known
    assert agent_motion(a.pose, fut) == (pytest.approx(speed), None)
    assert agent_motion(a.pose, [None] * 6) == (None, None)


def test_a_braking_lead_in_the_path():
    s = sample(straight(10, decel=3.0), [car(22.0 + EGO_HALF_LENGTH + 2.25, 0.4, vx=8.0, ax=-3.0),
                                         car(15.0, 3.6, vx=10.0, cid="car1")])  # car1: the next lane
    assert s.meta_action == {"lateral": "straight", "longitudinal": "decelerate"}
    f = annotation_facts(s)
    assert f["lead"]["distance"] == pytest.approx(22.0)
    assert f["lead"]["braking"] and not f["lead"]["stopped"]
    assert f["cue"] == "lead_brake" and f["counts"] == {"car": 2}
    cot, _ = draft(s)
    assert dict(parse_fact_line(cot["short"])) == {"Pedestrian": "none", "Lead": "10 to 25 m ahead, braking"}
    assert parse_decision(cot["short"]) == (("lead_brake", "car"), "slow down and hold my lane")
    assert parse_decision(cot["long"]) == parse_decision(cot["short"])
    assert "Within 30 m: 2 cars." in cot["long"]
    assert "Target attributes: The car in my path slows by 3.0 m/s^2." in cot["long"]


def test_the_same_lead_steady_is_followed_and_a_stopped_one_blocks():
    lead = car(20.0, 0.0, vx=10.0)
    f = annotation_facts(sample(straight(10), [lead]))
    assert f["cue"] == "lead_follow" and not f["lead"]["braking"]
    stopped = car(20.0, 0.0, cid="bus0", category="bus", size=(12.0, 3.0))
    s = sample(straight(6, decel=2.0), [stopped])
    cot, f = draft(s)
    assert f["lead"]["stopped"] and f["cue"] == "blocked"
    assert parse_decision(cot["short"]) == (("blocked", "bus"), "slow to a stop and hold my lane")
    assert "Lead: 10 to 25 m ahead, stopped." in cot["short"]


def test_pedestrians_in_the_path_beside_it_and_on_the_pavement():
    ped = lambda x, y: Agent(id="p", category="pedestrian", size=[0.8, 0.6], pose=[x, y, 0.0], future=[None] * 6)  # noqa: E731
    stop = straight(8, decel=4.0)
    f = annotation_facts(sample(stop, [ped(12.0, 0.5)]))
    assert f["pedestrian"] == {"distance": pytest.approx(12.0 - EGO_HALF_LENGTH, abs=0.05), "side": "in my path",
                              "speed": None}
    assert f["cue"] == "pedestrian"
    cot, _ = draft(sample(stop, [ped(12.0, 0.5)]))
    assert parse_decision(cot["short"])[0] == ("pedestrian", "ahead")
    assert annotation_facts(sample(stop, [ped(12.0, 2.2)]))["pedestrian"]["side"] == "on the left"
    assert annotation_facts(sample(stop, [ped(12.0, -4.0)]))["pedestrian"] is None  # the pavement: not named
    # keeping speed past one in the path reads as it leaving the path
    cot, f = draft(sample(straight(8), [ped(12.0, 0.5)]))
    assert f["cue"] == "pedestrian_clear"
    assert parse_decision(cot["short"])[0] == ("pedestrian_leaving",)


def test_a_turn_a_lane_change_a_wait_and_a_free_road():
    turn = [[4, 0], [8, 0.5], [11, 2], [13, 4.5], [14, 7.5], [14.5, 11]]
    cot, f = draft(sample(turn, command="LEFT"))
    assert f["meta_action"]["lateral"] == "left turn" and f["cue"] == "route_turn"
    assert parse_decision(cot["short"])[0] == ("route_turn", "left")
    assert "The mission goal is to turn left; my path turns left." in cot["long"]
    change = [[5, 0], [10, -0.3], [15, -1.0], [20, -2.0], [25, -2.8], [30, -3.2]]
    cot, f = draft(sample(change))
    assert f["meta_action"]["lateral"] == "right lane change" and f["cue"] == "lane_free"
    assert parse_decision(cot["short"]) == (("lane_free", "right"), "keep speed and change to the right lane")
    # a gentle bend (radius 150 m at 10 m/s): 2.98 m to the left after 30 m, which GPT-Driver's rule calls a lane
    # change; its heading has turned 11.5 degrees, so the draft reads a bend
    arc = [[150 * math.sin(5 * k / 150), 150 * (1 - math.cos(5 * k / 150))] for k in range(1, 7)]
    cot, f = draft(sample(arc))
    assert f["meta_action"]["lateral"] == "left lane change" and (f["bend"], f["cue"]) == ("left", "curve")
    assert parse_decision(cot["short"]) == (("curve", "left"), "keep speed and follow the bend")
    assert "my path bends left." in cot["long"]
    cot, f = draft(sample([[0, 0]] * 6, speed=0.0))
    assert f["cue"] == "waiting" and parse_decision(cot["short"])[1] == "stay stopped and hold my lane"
    cot, f = draft(sample(straight(10)))
    assert f["cue"] == "free"
    assert cot["short"] == ("Pedestrian: none. Lead: none. Ego decision: Nothing blocks my lane, so I keep speed and "
                            "hold my lane. Meta-action: straight, keep speed.")


def test_every_reader_of_a_cot_reads_the_drafts(tmp_path):
    # the synthetic world's scenes stand in for annotated ones: agents, futures and meta-actions of every kind
    from data.world import synth_sample

    samples = [synth_sample(5, "train", i, cameras=()).sample for i in range(120)]
    world_worst = {mode: max(repetition_score(s.cot[mode]) for s in samples) for mode in ("short", "long")}
    for s in samples:
        s.cot, _ = draft(s)
    for mode in ("short", "long"):
        targets = [format_target(s, mode) for s in samples]
        parsed = [parse_output(t) for t in targets]
        assert format_reward(parsed).tolist() == [1.0] * len(samples)
        assert meta_action_reward(parsed, samples).tolist() == [1.0] * len(samples)
        assert {cot_mode_of(p.think) for p in parsed} == {mode}
        assert all(parse_decision(s.cot[mode])[0][0] != "unparsed" for s in samples)
        # the drafts repeat themselves no more than the world's own CoTs of the same scenes (0.05 long, 0.03 short)
        worst = max(repetition_score(s.cot[mode]) for s in samples)
        assert worst <= world_worst[mode], (mode, worst, world_worst)
    assert len({parse_decision(s.cot["short"])[0][0] for s in samples}) >= 7


def test_drafted_facts_agree_with_the_worlds_generator():
    """An independent reference for the geometry: the world computes its facts from its road model (lanes, road
    edges), the draft from the boxes and the GT path alone. Measured on 2000 train scenes of the demo's world:
    pedestrian presence agrees in 92.8 %, lead-vehicle presence in 92.4 % (where they differ, the world's facts need
    its map: a pedestrian on the road but in another lane, a parked car the ego's path swerves around)."""
    from data.world import synth_sample

    ped_ok = lead_ok = n = 0
    lane_free = Counter()
    for i in range(300):
        w = synth_sample(0, "val", i, cameras=())
        f = annotation_facts(w.sample)
        if f["cue"] == "lane_free":
            lane_free[bool(w.facts["lane_change"])] += 1
        ped_ok += (w.facts["pedestrian"] is None) == (f["pedestrian"] is None)
        world_lead = w.facts["lead"] is not None and w.facts["lead"]["distance"] <= 50 or (
            w.facts["blocked"] is not None and w.facts["blocked"]["distance"] <= 50)
        lead_ok += world_lead == (f["lead"] is not None)
        n += 1
    assert ped_ok / n > 0.88 and lead_ok / n > 0.85, (ped_ok / n, lead_ok / n)
    # "a free lane lets me move over" is a change of lane in the world, not a bend (102 of 103 in 1000 train scenes)
    assert lane_free[True] >= 20 and lane_free[False] <= 0.05 * lane_free[True], lane_free


def test_command_writes_every_sample_with_its_cot_and_paths_that_still_resolve(tmp_path, capsys):
    src_dir = tmp_path / "nusc"
    (src_dir / "img").mkdir(parents=True)
    Image.new("RGB", (16, 9)).save(src_dir / "img" / "a.jpg")
    s1 = sample(straight(10), [car(20.0, 0.0, vx=10.0)], sid="a")
    s1.images = [{"camera": "CAM_FRONT", "path": "img/a.jpg"}]
    s1.qa = [{"domain": "ego decision", "q": "What now?", "a": "Go on."}]
    s2 = sample(straight(10), sid="b")
    s2.cot = {"short": "kept short", "long": "kept long"}
    write_jsonl(src_dir / "train.jsonl", [s1, s2])
    out = tmp_path / "cot" / "train.jsonl"
    assert cli(["data", "rp-cot", "--data", str(src_dir / "train.jsonl"), "--out", str(out), "--keep-existing"]) == 0
    assert "drafted the RP-CoT of 1 of 2 samples" in capsys.readouterr().out
    got = read_samples(out, check_images=True)  # the image path was rewritten relative to the new file
    assert [s.id for s in got] == ["a", "b"]
    assert got[0].cot == draft(s1)[0] and got[1].cot == s2.cot and got[0].qa == s1.qa
    meta = json.loads(out.with_suffix(".meta.json").read_text())
    assert meta == {"source": str(src_dir / "train.jsonl"), "samples": 2, "drafted": 1, "kept": 1,
                    "cues": {"lead_follow": 1}}
    assert cli(["data", "rp-cot", "--data", str(src_dir / "train.jsonl"), "--out", str(out)]) == 0
    assert read_samples(out)[1].cot == draft(s2)[0]  # without --keep-existing every sample is redrafted


@pytest.mark.parametrize("case", ["same", "bad_line", "missing"])
def test_command_errors_are_one_line(tmp_path, capsys, case):
    src = tmp_path / "train.jsonl"
    write_jsonl(src, [sample(straight(10))])
    if case == "bad_line":
        src.write_text(src.read_text() + "{not json\n")
    args = {"same": [str(src), str(src)], "bad_line": [str(src), str(tmp_path / "o.jsonl")],
            "missing": [str(tmp_path / "none.jsonl"), str(tmp_path / "o.jsonl")]}[case]
    before = src.read_bytes()
    assert cli(["data", "rp-cot", "--data", args[0], "--out", args[1]]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("drive-r1: error:")
    expect = {"same": "--out must differ", "bad_line": "train.jsonl:2", "missing": "none.jsonl"}[case]
    assert expect in err
    assert src.read_bytes() == before and not (tmp_path / "o.jsonl").exists()
