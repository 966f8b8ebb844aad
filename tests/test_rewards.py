"""The four rewards and the composite, each against numbers worked out by hand."""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_rewards_helpers import agent, sample

from data.text import format_trajectory
from rewards.rewards import (
    ABLATIONS,
    RewardConfig,
    collision_penalty,
    compute_rewards,
    cue_reward,
    facts_reward,
    format_reward,
    meta_action_reward,
    mode_reward,
    parse_meta_action,
    repetition_penalty,
    repetition_score,
    trajectory_reward,
)

GT = [(2.0 * (t + 1), 0.0) for t in range(6)]


def traj_text(pts, think="Meta-action: straight, keep speed."):
    return (f"<think>{think}</think>\n" if think is not None else "") + format_trajectory(pts)


def shifted(step_offsets):
    return [(x + step_offsets.get(t, (0, 0))[0], y + step_offsets.get(t, (0, 0))[1]) for t, (x, y) in enumerate(GT)]


def test_trajectory_reward_hand_values():
    s = sample(future=GT)
    # d = ln 3: e^-d = 1/3, so R = (2/3) / (4/3) = 0.5 exactly. ln 3 = 1.0986 is written with 2 decimals: 1.10.
    cases = [
        (GT, 1.0),
        (shifted({2: (0.0, 1.10)}), 2 * math.exp(-1.10) / (1 + math.exp(-1.10))),
        (shifted({0: (3.0, 4.0)}), 0.013385701848569113),  # d = 5: 2e^-5 / (1 + e^-5)
        (shifted({0: (3.0, 4.0), 5: (-3.0, 4.0)}), 2 * math.exp(-math.sqrt(50)) / (1 + math.exp(-math.sqrt(50)))),
    ]
    r = trajectory_reward([traj_text(p) for p, _ in cases], [s] * len(cases))
    np.testing.assert_allclose(r, [v for _, v in cases], rtol=1e-12)
    assert abs(2 * (1 / 3) / (1 + 1 / 3) - 0.5) < 1e-15


def test_trajectory_reward_mean_mode_and_mask():
    s = sample(future=GT)
    text = traj_text(shifted({0: (3.0, 4.0), 5: (-3.0, 4.0)}))
    d_mean = (5 + 5) / 6
    (r_mean,) = trajectory_reward([text], [s], mode="mean")
    assert r_mean == pytest.approx(2 * math.exp(-d_mean) / (1 + math.exp(-d_mean)), rel=1e-12)
    masked = sample(future=GT, mask=[1, 1, 1, 1, 1, 0])  # the error at step 6 is not seen; d = 5 stacked
    (r,) = trajectory_reward([text], [masked])
    assert r == pytest.approx(0.013385701848569113, rel=1e-12)
    d_mean_masked = 5 / 5
    (r,) = trajectory_reward([text], [masked], mode="mean")
    assert r == pytest.approx(2 * math.exp(-d_mean_masked) / (1 + math.exp(-d_mean_masked)), rel=1e-12)
    with pytest.raises(ValueError, match="distance mode"):
        trajectory_reward([text], [s], mode="max")


def test_trajectory_reward_linear_shape():
    """1 - min(d, 10) / 2, hand-computed: d = 0, 5 (stacked), 10/6 (mean), past the 10 m cap, and a parse failure
    scores as the cap (-4) where the paper's shape gives 0."""
    s = sample(future=GT)
    far = shifted({0: (30.0, 40.0)})  # d = 50 stacked, capped at 10
    texts = [traj_text(GT), traj_text(shifted({0: (3.0, 4.0)})), traj_text(far), "<trajectory>[(1, 2)]</trajectory>"]
    r = trajectory_reward(texts, [s] * 4, shape="linear")
    np.testing.assert_allclose(r, [1.0, 1.0 - 5 / 2, -4.0, -4.0], rtol=1e-12)
    (r_mean,) = trajectory_reward([traj_text(shifted({0: (3.0, 4.0), 5: (-3.0, 4.0)}))], [s], "mean", "linear")
    assert r_mean == pytest.approx(1.0 - (10 / 6) / 2, rel=1e-12)
    # the tangent of the paper's shape at d = 0: the two agree to first order for a small error
    small = [traj_text(shifted({2: (0.0, 0.01)}))]
    assert trajectory_reward(small, [s], shape="linear")[0] == pytest.approx(trajectory_reward(small, [s])[0], abs=1e-4)
    with pytest.raises(ValueError, match="shape"):
        trajectory_reward(texts, [s] * 4, shape="cubic")
    with pytest.raises(ValueError, match="reward config: shape 'cubic'"):
        RewardConfig(shape="cubic")
    total, comps = compute_rewards(texts[:2], [s] * 2, RewardConfig(shape="linear", format=False, repetition=False,
                                                                     meta_action=False, w_trajectory=2.0))
    np.testing.assert_allclose(total, [2.0, 2.0 * (1.0 - 5 / 2)], rtol=1e-12)


def test_trajectory_reward_zero_on_parse_failure():
    s = sample(future=GT)
    r = trajectory_reward(["", "<trajectory>[(1, 2)]</trajectory>", traj_text(GT)[:-3]], [s] * 3)
    np.testing.assert_array_equal(r, [0.0, 0.0, 0.0])


@pytest.mark.parametrize(
    "text,with_think,without_think",
    [
        (traj_text(GT), 1, 0),
        (traj_text(GT) + "<|im_end|>", 1, 0),
        ("\n" + traj_text(GT) + "\n", 1, 0),
        (traj_text(GT, think=None), 0, 1),
        (traj_text(GT, think=None) + "</s>", 0, 1),
        (traj_text(GT, think="   "), 0, 0),  # blank reasoning does not count as reasoning
        ("Answer: " + traj_text(GT), 0, 0),
        (traj_text(GT) + " done", 0, 0),
        (traj_text(GT) + "<|im_end|><|im_end|>", 0, 0),
        (traj_text(GT[:5]), 0, 0),
        (traj_text(GT).replace("<think>", ""), 0, 0),
    ],
)
def test_format_reward(text, with_think, without_think):
    assert format_reward([text])[0] == with_think
    assert format_reward([text], require_think=False)[0] == without_think


@pytest.mark.parametrize(
    "think,expected",
    [
        ("Meta-action: left lane change, decelerate.", ("left lane change", "decelerate")),
        ("meta-action :  LEFT   lane change ,Decelerate", ("left lane change", "decelerate")),
        ("Meta action: right turn, stop.\nMeta-action: straight, accelerate.", ("straight", "accelerate")),
        ("A truck ahead. I will not turn. Going straight and keep speed", ("straight", "keep speed")),
        ("Maybe a left turn... no: right turn, then stop.", ("right turn", "stop")),  # last mention wins
        ("Meta-action: hover, stop. Then a left turn.", ("left turn", "stop")),  # unknown phrase: fallback
        ("nothing useful here", (None, None)),
        ("", (None, None)),
    ],
)
def test_parse_meta_action(think, expected):
    assert parse_meta_action(think) == expected


def test_meta_action_reward_halves():
    s = sample(meta=("left turn", "decelerate"))
    texts = [
        traj_text(GT, "Meta-action: left turn, decelerate."),
        traj_text(GT, "Meta-action: left turn, stop."),
        traj_text(GT, "Meta-action: straight, decelerate."),
        traj_text(GT, "Meta-action: right turn, accelerate."),
        traj_text(GT, think=None),  # no reasoning, nothing stated
        "<think>Meta-action: left turn, decelerate.</think>",  # trajectory missing: the decision still counts
    ]
    np.testing.assert_array_equal(meta_action_reward(texts, [s] * len(texts)), [1.0, 0.5, 0.5, 0.0, 0.0, 1.0])


def test_repetition_hand_value():
    think = "The car ahead is slow. The car ahead is slow. We keep the lane."
    # sentences: 3, one repeated -> 1/3; 14 words, 11 4-grams, 9 distinct -> 1 - 9/11 = 2/11.
    assert repetition_score(think) == pytest.approx(0.5 / 3 + 0.5 * 2 / 11, rel=1e-12)
    texts = [traj_text(GT, think), traj_text(GT, "One two three four five."), traj_text(GT, think=None)]
    np.testing.assert_allclose(repetition_penalty(texts), [-(0.5 / 3 + 1 / 11), 0.0, 0.0], rtol=1e-12)


def test_repetition_bounds_and_monotone():
    loop = "Check the left mirror. "
    scores = [repetition_score(loop * k) for k in (1, 2, 4, 16, 256)]
    assert scores == sorted(scores) and scores[0] == 0.0 and 0.9 < scores[-1] <= 1.0
    # '.' inside a number does not end a sentence: otherwise "5 m ahead" would be a repeated step (score 1/6).
    # 11 words, 8 distinct 4-grams, 3 distinct sentences -> 0.
    assert repetition_score("2.5 m ahead. 3.5 m ahead. ok ok ok") == 0.0


def test_collision_penalty_by_hand():
    # A car parked in the ego lane (x 9 .. 13 m) the whole future. The GT stops short of it (x <= 6 m); a plan that
    # keeps speed reaches it at steps 4, 5 and 6 (x 8, 10, 12 m: the ego box spans x - 1.25 .. x + 2.25).
    car = agent("car", 4.0, 2.0, {t: (11.0, 0.0, 0.0) for t in range(6)})
    stop = [(1.0, 0.0), (2.0, 0.0), (3.0, 0.0), (4.0, 0.0), (5.0, 0.0), (6.0, 0.0)]
    keep = [(2.0 * (t + 1), 0.0) for t in range(6)]
    swerve = [(2.0 * (t + 1), 0.5 * (t + 1) ** 2) for t in range(6)]  # y 12.5 m at x 10: clear of the car
    s = sample(future=stop, agents=[car])
    masked = sample(future=stop, mask=[1, 1, 1, 0, 0, 0], agents=[car])  # the hits fall on unknown GT steps
    on_car = sample(future=keep, agents=[car])  # the GT itself overlaps the car there: no plan is blamed
    person = sample(future=stop, agents=[agent("pedestrian", 0.8, 0.8, {t: (11.0, 0.0, 0.0) for t in range(6)})])
    texts = [traj_text(keep), traj_text(stop), traj_text(swerve), "no trajectory", traj_text(keep), traj_text(keep),
             traj_text(keep)]
    got = collision_penalty(texts, [s, s, s, s, masked, on_car, person])
    assert got.tolist() == [-1.0, 0.0, 0.0, 0.0, 0.0, 0.0, -1.0]  # ST-P3 counts pedestrians too
    assert collision_penalty([traj_text(keep)], [person], "uniad").tolist() == [0.0]  # vehicles only
    total, comps = compute_rewards(texts[:2], [s, s], RewardConfig(collision=True, w_collision=2.0))
    assert comps["collision"].tolist() == [-1.0, 0.0]
    assert total.tolist() == pytest.approx((comps["trajectory"] + comps["format"] + comps["repetition"]
                                            + comps["meta_action"] + 2.0 * comps["collision"]).tolist())
    assert compute_rewards(texts[:1], [s])[0][0] == pytest.approx(compute_rewards(texts[:1], [s])[1]["trajectory"][0]
                                                                   + 1.0 + comps["repetition"][0]
                                                                   + comps["meta_action"][0])  # off by default
    assert "collision" not in compute_rewards(texts[:1], [s])[1]  # and not computed then: it costs a collision test


def test_composite_weights_switches_and_ablations():
    s = sample(future=GT, meta=("straight", "keep speed"))
    think = "The car ahead is slow. The car ahead is slow. Meta-action: straight, stop."
    text = traj_text(shifted({0: (3.0, 4.0)}), think)
    total, comps = compute_rewards([text], [s])
    t, f, r, m = comps["trajectory"][0], comps["format"][0], comps["repetition"][0], comps["meta_action"][0]
    assert (t, f, m) == (pytest.approx(0.013385701848569113), 1.0, 0.5)
    assert r < 0
    assert total[0] == pytest.approx(t + f + r + m)
    total_tf, comps_tf = compute_rewards([text], [s], ABLATIONS["T&F"])
    assert total_tf[0] == pytest.approx(t + f) and set(comps_tf) == set(comps)  # all logged, two summed
    assert compute_rewards([text], [s], ABLATIONS["T&F+R"])[0][0] == pytest.approx(t + f + r)
    cfg = RewardConfig(w_trajectory=2.0, w_format=0.5, repetition=False, w_meta_action=3.0)
    assert compute_rewards([text], [s], cfg)[0][0] == pytest.approx(2 * t + 0.5 * f + 3 * m)
    assert RewardConfig.from_dict({"meta_action": False}).weights()["meta_action"] == 0.0
    with pytest.raises(ValueError, match="unknown key"):
        RewardConfig.from_dict({"metaaction": False})
    with pytest.raises(ValueError, match="completions"):
        compute_rewards([text, text], [s])


def test_cue_reward_by_hand():
    red = sample("s0", cot={"short": "The light ahead is red, so I slow to a stop. Meta-action: straight, decelerate."})
    trailer = sample("s1", cot={"long": "Traffic knowledge: ... Ego decision: A stopped trailer blocks my lane, so I "
                                        "slow down and start moving to the left lane."})
    none = sample("s2")  # no reference CoT (DriveLM, say): never rewarded
    cases = [
        (red, "A red light is ahead, so I slow down.", 1.0),  # same cue and fact, reworded, other action
        (red, "The traffic light shows green, so I keep speed.", 0.5),  # the family only
        (red, "The car ahead is braking, so I slow down.", 0.0),  # another cue
        (red, None, 0.0),  # no reasoning
        (trailer, "A stopped trailer blocks my lane, so I stop.", 1.0),  # the long CoT's decision sentence
        (trailer, "A stopped construction vehicle blocks my lane, so I stop.", 0.5),
        (none, "A red light is ahead, so I slow down.", 0.0),
    ]
    got = cue_reward([traj_text(GT, think) for _, think, _ in cases], [s for s, _, _ in cases])
    assert got.tolist() == [want for _, _, want in cases]
    total, comps = compute_rewards([traj_text(GT, cases[1][1])], [red], RewardConfig(cue=True, w_cue=2.0))
    assert comps["cue"][0] == 0.5 and total[0] == pytest.approx(sum(comps[c][0] for c in comps if c != "cue") + 1.0)
    assert "cue" not in compute_rewards([traj_text(GT)], [red])[1]  # off by default, not even computed


def test_facts_reward_by_hand():
    ref = "Light: red, 25 to 50 m ahead. Pedestrian: none. Lead: none. Lane: clear. Road: straight. The light is red."
    s = sample("s0", cot={"short": ref})
    cases = [
        ("Light: red, 25 to 50 m ahead. Pedestrian: none. Lead: none. Lane: clear. Road: straight. Go.", 1.0),
        ("Light: red, more than 50 m ahead. Pedestrian: none. Lead: none. Lane: clear. Road: straight.", 0.8),
        ("Light: red, 25 to 50 m ahead. Pedestrian: none. Lead: none. Lane: straight. Lane: clear.", 0.6),  # inserted
        ("Light: red, 25 to 50 m ahead. The light is red, so I stop.", 0.2),  # the line stops after one clause
        ("The light is red, so I stop.", 0.0),
        (None, 0.0),
    ]
    got = facts_reward([traj_text(GT, think) for think, _ in cases], [s] * len(cases))
    assert got.tolist() == pytest.approx([want for _, want in cases])
    assert facts_reward([traj_text(GT, cases[0][0])], [sample("s1")]).tolist() == [0.0]  # no reference line
    total, comps = compute_rewards([traj_text(GT, cases[1][0])], [s], RewardConfig(facts=True, w_facts=2.0))
    assert comps["facts"][0] == pytest.approx(0.8)
    assert total[0] == pytest.approx(sum(comps[c][0] for c in comps if c != "facts") + 1.6)
    assert "facts" not in compute_rewards([traj_text(GT)], [s])[1]  # off by default, not even computed


def test_mode_reward_by_hand():
    long_think = "Light: none. Traffic knowledge: Keep right. Ego decision: Nothing blocks my lane, so I go."
    short_think = "Light: none. Nothing blocks my lane, so I keep speed."
    hard, easy, unsplit = sample("h"), sample("e"), sample("u")
    hard.cot_mode, easy.cot_mode = "long", "short"
    texts = [traj_text(GT, long_think), traj_text(GT, short_think), traj_text(GT, None)]
    assert mode_reward(texts, [hard] * 3).tolist() == [1.0, 0.0, 0.0]  # no reasoning has no mode
    assert mode_reward(texts, [easy] * 3).tolist() == [0.0, 1.0, 0.0]
    assert mode_reward(texts, [unsplit] * 3).tolist() == [0.0, 0.0, 0.0]  # a sample the split did not see
    total, comps = compute_rewards(texts[:1], [hard], RewardConfig(mode=True, w_mode=0.5))
    assert comps["mode"][0] == 1.0 and total[0] == pytest.approx(sum(comps[c][0] for c in comps if c != "mode") + 0.5)
    assert "mode" not in compute_rewards(texts[:1], [hard])[1]  # off by default, not even computed
