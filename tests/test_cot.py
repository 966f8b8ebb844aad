"""RP-CoT and QA text: domain order, the decision line, length budgets, and answers that match the scene."""

import re

import numpy as np
import pytest

from data.cot import (
    BRACKETS,
    FAR,
    LONG_LABELS,
    distance_bracket,
    fact_line,
    long_cot,
    parse_decision,
    qa_pairs,
    short_cot,
)
from data.schema import QA_DOMAINS
from data.text import format_decision
from data.world import synth_sample


@pytest.fixture(scope="module")
def items():
    return [synth_sample(11, "train", i, cameras=()) for i in range(250)]


def test_distance_brackets_by_hand():
    assert [distance_bracket(d) for d in (0.0, 9.99, 10.0, 24.9, 25.0, 49.9, 50.0, None)] == [
        "within 10 m", "within 10 m", "10 to 25 m", "10 to 25 m", "25 to 50 m", "25 to 50 m", FAR, FAR]
    assert len(BRACKETS) == 3


def test_long_cot_walks_the_five_domains_in_order(items):
    for it in items:
        text = it.sample.cot["long"]
        pos = [text.find(label) for label in LONG_LABELS]
        assert all(p >= 0 for p in pos) and pos == sorted(pos), text
        assert text.endswith(format_decision(it.sample.meta_action))
        assert len(text.split()) <= 100, (len(text.split()), text)


def test_short_cot_is_short_and_ends_with_the_decision(items):
    for it in items:
        text = it.sample.cot["short"]
        assert text.endswith(format_decision(it.sample.meta_action))
        rest = text.removeprefix(fact_line(it.facts) + " ")
        assert rest != text and len(rest.split()) <= 27, text
        assert 1 <= len(re.findall(r"[.!?](\s|$)", rest)) <= 2, text


def test_each_cot_mode_opens_with_its_own_label_after_the_facts(items):
    """The first word after the fact line chooses the mode and nothing else: the long CoT's first label, or the
    short CoT's "Ego decision:" (the long CoT's last). The cue comes after it, so GRPO can learn the cue within a
    mode without moving the mode (data.cot.short_cot says why)."""
    for it in items:
        facts = fact_line(it.facts) + " "
        long_rest, short_rest = (it.sample.cot[m].removeprefix(facts) for m in ("long", "short"))
        assert long_rest.startswith(LONG_LABELS[0] + " "), long_rest
        assert short_rest.startswith(LONG_LABELS[-1] + " "), short_rest
        assert long_rest.split()[0] != short_rest.split()[0]
        assert parse_decision(it.sample.cot["short"]) == parse_decision(it.sample.cot["long"])


def test_fact_line_by_hand():
    f = {"light": {"state": "red", "distance": 30.0}, "pedestrian": None, "blocked": None, "bend": "left",
         "lead": {"distance": 12.0, "braking": True, "stopped": False, "category": "car"}}
    assert fact_line(f) == ("Light: red, 25 to 50 m ahead. Pedestrian: none. Lead: 10 to 25 m ahead, braking. "
                            "Lane: clear. Road: bends left.")
    f = {"light": None, "pedestrian": {"distance": 8.0, "side": "in the ego lane"}, "lead": None, "bend": "straight",
         "blocked": {"distance": 60.0, "category": "trailer"}}
    assert fact_line(f) == ("Light: none. Pedestrian: within 10 m ahead in the ego lane. Lead: none. "
                            "Lane: blocked more than 50 m ahead. Road: straight.")


def test_both_cots_open_with_facts_that_agree_with_the_qa_answers(items):
    """The fact line says what the stage-1 answers say, question by question (so stage-1 taught the same facts)."""
    seen = set()
    for it in items:
        facts = fact_line(it.facts)
        assert it.sample.cot["short"].startswith(facts + " ") and it.sample.cot["long"].startswith(facts + " ")
        light, ped, lead, braking, lane, road = (qa["a"] for qa in it.sample.qa[:6])
        parts = dict(p.split(": ", 1) for p in facts.split(". "))
        assert (parts["Light"] == "none") == light.startswith("There is no")
        if not light.startswith("There is no"):
            assert parts["Light"].split(",")[0] == light.removeprefix("It is ").rstrip(".")
        assert (parts["Pedestrian"] == "none") == ped.startswith("No"), (facts, ped)
        if ped.startswith("Yes"):
            assert parts["Pedestrian"] == ped.removeprefix("Yes, ").rstrip(".")
        assert (parts["Lead"] == "none") == lead.startswith("There is no")
        if parts["Lead"] != "none":
            assert parts["Lead"].startswith(lead.removeprefix("It is ").rstrip("."))
            assert ("braking" in parts["Lead"]) == braking.startswith("Yes")
        assert (parts["Lane"] == "clear") == ("clear" in lane)
        assert (parts["Road"].rstrip(".") == "straight") == (road == "It runs straight."), (facts, road)
        seen |= {k for k, v in parts.items() if v.rstrip(".") not in ("none", "clear", "straight")}
    assert seen == {"Light", "Pedestrian", "Lead", "Lane", "Road"}, seen


CUE_WORDS = {  # the visual fact each decisive cue must be named by
    "red_light": "red", "red_wait": "red", "yellow_stop": "yellow", "yellow_go": "yellow", "green_light": "green",
    "green_start": "green", "pedestrian": "pedestrian", "pedestrian_clear": "pedestrian", "blocked_change": "block", "blocked_stop": "block",
    "lead_brake": "brak", "curve": "bend",
}


def test_cot_names_the_cue_that_drives_the_decision(items):
    seen = set()
    for it in items:
        word = CUE_WORDS.get(it.facts["cue"])
        if word is None:
            continue
        seen.add(it.facts["cue"])
        assert word in it.sample.cot["short"].lower() and word in it.sample.cot["long"].lower(), it.sample.cot
    assert {"red_light", "pedestrian", "blocked_change", "lead_brake", "curve"} <= seen


def test_qa_answers_match_the_scene_facts(items):
    for it in items:
        f, qa = it.facts, it.sample.qa
        assert 7 <= len(qa) <= 8 and qa[-1]["domain"] == "ego decision"
        assert all(x["domain"] in QA_DOMAINS for x in qa)
        for x in qa:
            q, a = x["q"], x["a"]
            if "light" in q and "brake" not in q:
                assert (f["light"]["state"] in a) if f["light"] else ("no traffic light" in a)
            elif "pedestrian" in q or "walking" in q:
                p = f["pedestrian"]
                assert a.startswith("Yes") == (p is not None)
                if p:
                    assert distance_bracket(p["distance"]) in a and p["side"] in a
            elif "gap to the car" in q or "distance to the lead" in q or "How far ahead" in q:
                lead = f["lead"]
                assert (distance_bracket(lead["distance"]) in a) if lead else a.startswith("There is no vehicle")
            elif "braking" in q or "brake lights" in q:
                lead = f["lead"]
                assert a.startswith("Yes") == lead["braking"] if lead else a.startswith("There is no vehicle")
            elif "blocked" in q or "obstacle in your lane" in q:
                assert a.startswith("Yes") == (f["blocked"] is not None)
            elif "continue in your lane" in q:
                assert a.startswith("Yes") == (f["blocked"] is None)
            elif "bend" in q or "curve" in q or "straight" in q:
                assert (f["bend"] in a) if f["bend"] != "straight" else ("straight" in a)
            elif x["domain"] == "ego decision":
                assert a.endswith(format_decision(f["meta_action"]))


def test_every_scene_gets_the_same_question_set(items):
    # The same questions in the same order in every scene, whatever it holds: the questions cannot leak the cue.
    for it in items:
        domains = [x["domain"] for x in it.sample.qa]
        assert [domains.count(d) for d in ("element recognition", "target attributes", "traffic graph")] == [2, 2, 2]
        assert domains.count("ego decision") == 1 and domains.count("traffic knowledge") <= 1
        assert domains[:6] == ["element recognition"] * 2 + ["target attributes"] * 2 + ["traffic graph"] * 2
        assert "light" in it.sample.qa[0]["q"] and ("pedestrian" in it.sample.qa[1]["q"] or "walking" in it.sample.qa[1]["q"])


def test_phrasings_vary_but_a_seed_fixes_them(items):
    light_qs = {x["q"] for it in items for x in it.sample.qa if "colour" in x["q"] or "signal" in x["q"]
                or "red, yellow" in x["q"]}
    assert len(light_qs) >= 3
    f = items[0].facts
    a = (long_cot(f, np.random.default_rng(5)), short_cot(f, np.random.default_rng(5)),
         qa_pairs(f, np.random.default_rng(5)))
    b = (long_cot(f, np.random.default_rng(5)), short_cot(f, np.random.default_rng(5)),
         qa_pairs(f, np.random.default_rng(5)))
    assert a == b


def test_one_phrasing_per_cue_and_no_two_cues_open_alike(items):
    # A small model blends phrasings that share words ("The light ahead is ahead"); the generator writes the first
    # phrasing of each family, and the families' openings (first two words, slots filled) never coincide. The
    # three pedestrian families name the same object and count as one here.
    from data.cot import CUE_TEMPLATES, _template_regex, parse_decision

    openings: dict[str, set[str]] = {}
    for it in items:
        for mode in ("short", "long"):
            text = it.sample.cot[mode]
            (fam, *_), _ = parse_decision(text)
            clause = text[text.rfind(LONG_LABELS[-1]) + len(LONG_LABELS[-1]):]  # both modes label the decision
            clause = clause.strip().split(", so I ")[0]
            assert _template_regex(CUE_TEMPLATES[fam][0]).fullmatch(clause), (fam, clause)
            group = "pedestrian" if fam.startswith("pedestrian") else fam
            openings.setdefault(group, set()).add(" ".join(clause.lower().split()[:2]))
    assert len(openings) >= 8, openings
    for a in openings:
        for b in openings:
            assert a == b or not openings[a] & openings[b], (a, b, openings[a] & openings[b])


def test_parse_decision_reads_the_cue_back_from_either_cot(items):
    from data.cot import parse_decision

    family = {"red_light": "light", "red_wait": "light", "yellow_stop": "light", "yellow_go": "light",
              "green_light": "light", "green_start": "light", "turn": "turn", "pedestrian": "pedestrian",
              "blocked_change": "blocked", "blocked_stop": "blocked", "lead_brake": "lead_brake",
              "lead_follow": "lead_follow", "curve": "curve", "command_change": "command_change", "free": "free"}
    for it in items:
        short, long_ = (parse_decision(it.sample.cot[m]) for m in ("short", "long"))
        assert short is not None and short == long_, it.sample.cot
        cue = it.facts["cue"]
        if cue == "pedestrian_clear":
            assert short[0][0] in ("pedestrian_clear", "pedestrian_leaving")
        else:
            assert short[0][0] == family[cue], (cue, short)
        if cue.endswith("light") or cue in ("red_wait", "green_start", "yellow_stop", "yellow_go"):
            assert short[0][1] == it.facts["light"]["state"]


def test_parse_decision_by_hand():
    from data.cot import parse_decision

    red = (("light", "red"), "slow to a stop")
    assert parse_decision("The light ahead is red, so I slow to a stop. Meta: ...") == red
    assert parse_decision("<think>A red light is ahead, so I slow to a stop.</think><trajectory>") == red
    assert parse_decision("The traffic light shows green, so I keep speed and hold my lane.") == (
        ("light", "green"), "keep speed and hold my lane")
    # the long CoT: its knowledge sentence may name another cue; the Ego decision sentence is the one read
    long_ = ("Traffic knowledge: A red light means stopping before the stop line. Element recognition: I see a "
             "car ahead. Ego decision: The truck ahead is braking, so I slow down and hold my lane.")
    assert parse_decision(long_) == (("lead_brake", "truck"), "slow down and hold my lane")
    assert parse_decision("I am following a bus, so I keep speed and hold my lane.")[0] == ("lead_follow", "bus")
    assert parse_decision("Purple dragons fly, so I keep speed.") == (("unparsed", "purple dragons fly"), "keep speed")
    assert parse_decision("<trajectory>[(1.00, 0.00)]</trajectory>") is None
    assert parse_decision("") is None


def test_reasoning_accuracy_by_hand():
    from data.schema import PlanningSample
    from drive_r1.recipes.evaluate import reasoning_accuracy

    def sample(i, short):
        return PlanningSample(id=f"s{i}", scene="x", images=[], ego_history=[[0.0, 0.0]] * 4,
                              ego_status={"speed": 1.0}, command="FORWARD", future=[[0.0, 0.0]] * 6,
                              future_mask=[1] * 6, meta_action={}, cot={"short": short, "long": ""})

    samples = [sample(0, "The light ahead is red, so I slow to a stop."),
               sample(1, "A car is ahead in my lane, so I keep speed and hold my lane."),
               sample(2, "The road bends left ahead, so I keep speed and follow the bend."),
               sample(3, "The road ahead is clear, so I keep speed and hold my lane."),
               sample(4, "")]  # no reference decision: not counted
    preds = [{"id": "s0", "text": "<think>A red light is ahead, so I slow to a stop.</think>"},  # right, reworded
             {"id": "s1", "text": "<think>A truck is ahead in my lane, so I keep speed and hold my lane.</think>"},
             {"id": "s2", "text": "<think>A left bend is ahead, so I slow down and follow the bend.</think>"},
             # s3 has no prediction
             {"id": "s4", "text": "<think>The road ahead is clear, so I keep speed.</think>"}]
    r = reasoning_accuracy(samples, preds)
    assert r == {"n": 4, "cue": 2 / 4, "decision": 1 / 4,  # s1 names the family with the wrong vehicle
                 "said": {"curve": {"curve": 1}, "free": {"none": 1}, "lead_follow": {"lead_follow": 1},
                          "light": {"light": 1}}}
    assert reasoning_accuracy(samples[4:], preds) is None


def test_fact_accuracy_by_hand():
    from data.schema import PlanningSample
    from drive_r1.recipes.evaluate import fact_accuracy

    def sample(i, short):
        return PlanningSample(id=f"s{i}", scene="x", images=[], ego_history=[[0.0, 0.0]] * 4,
                              ego_status={"speed": 1.0}, command="FORWARD", future=[[0.0, 0.0]] * 6,
                              future_mask=[1] * 6, meta_action={}, cot={"short": short, "long": ""})

    red = "Light: red, 25 to 50 m ahead. Pedestrian: none. Lead: none. Lane: clear. Road: straight."
    lead = "Light: none. Pedestrian: none. Lead: 10 to 25 m ahead, braking. Lane: clear. Road: bends left."
    ped = "Light: none. Pedestrian: within 10 m ahead in the ego lane. Lead: none. Lane: clear. Road: straight."
    samples = [sample(0, red + " The light ahead is red, so I slow to a stop."), sample(1, lead), sample(2, ped),
               sample(3, "")]  # no reference fact line: not counted
    preds = [{"id": "s0", "text": f"<think>{red} The light ahead is red, so I slow to a stop.</think>"},
             # the lead clause dropped: only it is wrong, the clauses after it are found by their keys
             {"id": "s1", "text": "<think>Light: none. Pedestrian: none. Lane: clear. Road: bends left.</think>"},
             {"id": "s2", "text": ped},  # no <think>: the line does not open the reasoning, so nothing is stated
             {"id": "s3", "text": f"<think>{red}</think>"}]
    r = fact_accuracy(samples, preds)
    assert r["n"] == 3 and r["whole"] == 1 / 3
    want = {"Light": (2 / 3, 2 / 3, (1 + 1 / 2) / 2, 2), "Pedestrian": (2 / 3, 2 / 3, (1 + 0) / 2, 2),
            "Lead": (1 / 3, 2 / 3, (1 / 2 + 0) / 2, 2), "Lane": (2 / 3, 1.0, 2 / 3, 1),
            "Road": (2 / 3, 2 / 3, (1 / 2 + 1) / 2, 2)}
    assert list(r["by_key"]) == list(want)  # in the fact line's order
    for key, (exact, mode, recall, values) in want.items():
        c = r["by_key"][key]
        assert (c["exact"], c["always_mode"], c["recall"], c["values"]) == pytest.approx((exact, mode, recall, values)), key
    # the first clause of a key counts, not a later repeat
    twice = [{"id": "s0", "text": "<think>Light: none. Light: red, 25 to 50 m ahead.</think>"}]
    assert fact_accuracy(samples[:1], twice)["by_key"]["Light"]["exact"] == 0.0
    assert fact_accuracy(samples[3:], preds) is None


def test_always_mode_by_hand():
    from data.schema import PlanningSample
    from drive_r1.recipes.qa_probe import always_mode

    def sample(pairs):
        return PlanningSample(id="s", scene="x", images=[], ego_history=[[0.0, 0.0]] * 4, ego_status={"speed": 1.0},
                              command="FORWARD", future=[[0.0, 0.0]] * 6, future_mask=[1] * 6, meta_action={},
                              qa=[{"domain": d, "q": q, "a": a} for d, q, a in pairs])

    light, bend = ("element recognition", "Light?"), ("traffic graph", "Bend?")
    samples = [sample([(*light, "It is red."), (*bend, "It runs straight.")]),
               sample([(*light, "It is red."), (*bend, "It runs  straight.")]),  # the same answer, spaced apart
               sample([(*light, "There is no traffic light ahead."), (*bend, "It bends to the left.")]),
               sample([(*light, "It is green.")])]
    by_domain, by_q = always_mode(samples)
    assert by_q == {"Bend?": (3, 2 / 3), "Light?": (4, 2 / 4)}
    assert by_domain == {"element recognition": 2 / 4, "traffic graph": 2 / 3}


def test_mean_recall_by_hand():
    from drive_r1.recipes.qa_probe import mean_recall

    # "no" always right (9 pairs), "yes" right once of 3: exact rate 10 / 12, mean recall (1 + 1 / 3) / 2
    assert mean_recall({"no": [1] * 9, "yes": [1, 0, 0]}) == 2 / 3
    assert mean_recall({"no": [1] * 9, "yes": [0]}) == 0.5  # always "no": 1 / K
    assert mean_recall({}) == 0.0
