"""RP-CoT and stage-1 QA written from scene facts (see `data.world.generate.scene_facts` for the keys).

Both CoTs open with the fact line (`fact_line`): what the six stage-1 perception questions ask, in their order,
one short fixed-form clause each ("Light: red, 25 to 50 m ahead. Pedestrian: none. ..."). The long CoT then walks the
five domains in order, one labelled sentence each (LONG_LABELS), and ends with the decision line from
`data.text.format_decision`. The short CoT then has one sentence naming the decisive cue, under the long
CoT's last label ("Ego decision:"), plus the decision line.
Both say the visual fact the decision hinges on ("the traffic light shows red"), in one fixed phrasing per cue
(CUE_TEMPLATES), so the text is right only when the image was read. The other sentences' phrasings are drawn with the
caller's seeded generator, so a seed fixes the text.
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from .text import format_decision

LONG_LABELS = ("Traffic knowledge:", "Element recognition:", "Traffic graph:", "Target attributes:",
               "Ego decision:")
BRACKETS = ((10.0, "within 10 m"), (25.0, "10 to 25 m"), (50.0, "25 to 50 m"))
FAR = "more than 50 m"

KNOWLEDGE = {
    "red_light": ["A red light means stopping before the stop line.", "At a red signal traffic must wait at the line."],
    "red_wait": ["A red light means staying behind the stop line.", "At a red signal traffic must wait at the line."],
    "yellow_stop": ["A yellow light means stop if that can be done safely.",
                    "Yellow warns that red follows; stop when there is room."],
    "yellow_go": ["A yellow light may be passed when it is too late to stop safely.",
                  "Yellow means stop unless too close to stop safely."],
    "green_light": ["A green light allows driving on through the junction.", "Green means the junction may be crossed."],
    "green_start": ["A green light allows pulling away from the stop line.", "Green means waiting traffic may go."],
    "turn": ["A green light allows the turn; turns need a low speed.", "Turning at a junction calls for a slow speed."],
    "pedestrian": ["Pedestrians on the road have priority.", "A driver must yield to people crossing the road."],
    "pedestrian_clear": ["Pedestrians on the road have priority, but this one is clear of my path.",
                         "Yield to people crossing; one clear of my path needs no braking."],
    "blocked_change": ["A stopped vehicle in the lane is passed by changing to a free lane.",
                       "An obstacle in the lane calls for a lane change when the next lane is free."],
    "blocked_stop": ["A stopped vehicle in the lane must be waited behind if no lane is free.",
                     "With the lane blocked and no free lane, stop behind the obstacle."],
    "lead_brake": ["Brake lights ahead mean the gap is closing; brake in time.",
                   "When the vehicle ahead brakes, slow down to keep a safe gap."],
    "lead_follow": ["Keep a safe time gap to the vehicle ahead.", "Following traffic means matching its speed."],
    "curve": ["Speed and steering must follow the bend of the road.", "In a bend, follow the lane and keep speed safe."],
    "command_change": ["Change lanes only into a free lane.", "A lane change needs a clear gap in the next lane."],
    "free": ["On a clear road, hold the lane and a steady speed.", "With nothing ahead, keep the lane and speed."],
}


def distance_bracket(d: float | None) -> str:
    if d is None:
        return FAR
    for hi, name in BRACKETS:
        if d < hi:
            return name
    return FAR


def _pick(rng: np.random.Generator, options: list[str]) -> str:
    return options[int(rng.integers(len(options)))]


# The cue sentence's grammar: family -> its phrasings. `_cue_sentence` writes the first one and `parse_decision`
# reads them all back, so a generated CoT can be checked against the reference one for naming the same cue
# (`drive_r1.recipes.evaluate.reasoning_accuracy`). "the light ahead is red" and "a red light is ahead" read alike.
#
# One phrasing per family, and no two families open alike: a small model that has not yet learnt to tie the cue to
# the image writes its CoT like an n-gram model and blends phrasings that share words. With generator 1.1, which drew
# a phrasing at random, the demo's short-only row wrote "The light ahead is ahead" for 19 of 200 val scenes and "The
# car is ahead in my lane" for 10, and named the reference's cue in 29 % of them. With the first phrasing only, the
# same probe and steps named it in 42 % (long only: 24 -> 48 %). The other phrasings are the ones generator 1.1 also
# wrote; its data still scores.
CUE_TEMPLATES: dict[str, list[str]] = {
    "light": ["the traffic light shows {state}", "the light ahead is {state}", "a {state} light is ahead"],
    "turn": ["the light is {state} for my {command} turn"],
    "pedestrian": ["a pedestrian is crossing {side}", "a pedestrian is in the road {side}"],
    "pedestrian_leaving": ["a pedestrian ahead is leaving my path"],
    "pedestrian_clear": ["a pedestrian {side} is clear of my path"],
    "blocked": ["a stopped {category} blocks my lane", "my lane is blocked by a stopped {category}"],
    "lead_brake": ["the {category} ahead is braking", "the {category} ahead shows brake lights"],
    "lead_follow": ["I am following a {category}", "a {category} is ahead in my lane"],
    "curve": ["the road bends {bend} ahead", "a {bend} bend is ahead"],
    "command_change": ["the {command} lane is free for the requested change"],
    "free": ["nothing blocks my lane", "the road ahead is clear"],
    # Written only by `data.rpcot` (CoTs drafted from nuScenes / DriveLM annotations), never by the world:
    "route_turn": ["my route turns {direction} here"],
    "lane_free": ["a free {direction} lane lets me move over"],
    "waiting": ["the way ahead is not yet open"],
}
LIGHT_CUES = ("red_light", "red_wait", "yellow_stop", "yellow_go", "green_light", "green_start", "turn")


def _say(family: str, **slots: str) -> str:
    return CUE_TEMPLATES[family][0].format(**slots)


def _cue_sentence(f: dict[str, Any]) -> str:
    """The decisive visual fact, stated plainly (a phrasing of CUE_TEMPLATES)."""
    cue, light, ped, lead, blk = f["cue"], f["light"], f["pedestrian"], f["lead"], f["blocked"]
    if light is not None and cue in LIGHT_CUES:
        if cue == "turn":
            return _say("turn", state=light["state"], command=f["command"].lower())
        return _say("light", state=light["state"])
    if cue == "pedestrian" and ped is not None:
        return _say("pedestrian", side=ped["side"])
    if cue == "pedestrian_clear" and ped is not None:
        if ped["side"] == "in the ego lane":
            return _say("pedestrian_leaving")
        return _say("pedestrian_clear", side=ped["side"])
    if cue.startswith("blocked") and blk is not None:
        return _say("blocked", category=blk["category"].replace("_", " "))
    if cue == "lead_brake" and lead is not None:
        return _say("lead_brake", category=lead["category"])
    if cue == "lead_follow" and lead is not None:
        return _say("lead_follow", category=lead["category"])
    if cue == "curve":
        return _say("curve", bend=f["bend"])
    if cue == "command_change":
        return _say("command_change", command=f["command"].lower())
    return _say("free")


def _template_regex(template: str) -> re.Pattern:
    parts = re.split(r"\{(\w+)\}", template)  # literal, slot, literal, slot, ...
    rx = "".join(re.escape(p) if k % 2 == 0 else f"(?P<{p}>.+?)" for k, p in enumerate(parts))
    return re.compile(rx + r"\Z", re.IGNORECASE)


_CUE_REGEXES = [(fam, _template_regex(t)) for fam, ts in CUE_TEMPLATES.items() for t in ts]
_DECISION = re.compile(r"(?:Ego decision:\s*)?(?P<cue>[^.<>]+?), so I (?P<act>[^.<>]+?)\.")


def parse_decision(text: str) -> tuple[tuple[str, ...], str] | None:
    """((cue family, slot values...), action phrase) of a CoT's decision sentence, or None if it has none.

    The decision sentence is the long CoT's "Ego decision: ..." sentence if there is one, else the first sentence
    of the form "<cue>, so I <action>." (the short CoT). Phrasings of one family read the same: "the light ahead
    is red" and "a red light is ahead" both give ("light", "red")."""
    k = text.rfind(LONG_LABELS[-1])
    m = _DECISION.search(text, k if k >= 0 else 0)
    if m is None:
        return None
    clause = m.group("cue").strip()
    for fam, rx in _CUE_REGEXES:
        hit = rx.fullmatch(clause)
        if hit is not None:
            return (fam, *(v.lower() for v in hit.groupdict().values())), m.group("act").strip()
    return ("unparsed", clause.lower()), m.group("act").strip()


def _decision_phrase(f: dict[str, Any]) -> str:
    meta, cue = f["meta_action"], f["cue"]
    lon = {"accelerate": "speed up", "keep speed": "keep speed", "decelerate": "slow down",
           "stop": "stay stopped"}[meta["longitudinal"]]
    if cue in ("red_light", "yellow_stop", "pedestrian", "blocked_stop"):
        # the stop is beyond the horizon when the decision says keep speed
        lon = {"decelerate": "slow to a stop", "keep speed": "keep speed for now"}.get(meta["longitudinal"], lon)
    lat = meta["lateral"]
    if cue == "turn" and not lat.endswith("turn"):
        return f"{lon} and begin the {f['command'].lower()} turn"
    if lat == "straight":
        if f["lane_change"]:
            return f"{lon} and start moving to the {'left' if f['lane_change'] > 0 else 'right'} lane"
        return f"{lon} and hold my lane" if f["bend"] == "straight" else f"{lon} and follow the bend"
    if lat.endswith("lane change"):
        return f"{lon} and change to the {lat.split()[0]} lane"
    return f"{lon} and {lat.replace(' turn', '')}".replace(" and left", " and turn left").replace(
        " and right", " and turn right")


def _elements(f: dict[str, Any], rng: np.random.Generator) -> str:
    items = []
    if f["light"] is not None:
        items.append(f"a {f['light']['state']} light")
    if f["pedestrian"] is not None:
        items.append("a pedestrian in the road")
    if f["blocked"] is not None:
        items.append(f"a stopped {f['blocked']['category'].replace('_', ' ')}")
    if f["lead"] is not None:
        items.append(f"a {f['lead']['category']} ahead")
    if f["pavement_pedestrians"]:
        items.append("people on the pavement")
    if not items:
        return _pick(rng, ["No vehicles or lights ahead in my lane.", "Only the empty road ahead."])
    return _pick(rng, ["I see ", "Visible: "]) + ", ".join(items[:4]) + "."


def _graph(f: dict[str, Any]) -> str:
    n, e = f["lanes"]["count"], f["lanes"]["ego_from_right"]
    pos = "the only lane" if n == 1 else ("the right lane" if e == 1 else ("the left lane" if e == n else "a middle lane"))
    s = f"{n} lane{'s' if n > 1 else ''} my way, I am in {pos}"
    if f["intersection"] is not None:
        s += ", a junction ahead"
    elif f["bend"] != "straight":
        s += f", the road bends {f['bend']}"
    if f["blocked"] is not None:
        s += ", my lane is blocked"
    return s[0].upper() + s[1:] + "."


def _targets(f: dict[str, Any]) -> str:
    parts = []
    if f["light"] is not None:
        parts.append(f"stop line {distance_bracket(f['light']['distance'])} ahead")
    if f["pedestrian"] is not None:
        parts.append(f"pedestrian {distance_bracket(f['pedestrian']['distance'])} ahead {f['pedestrian']['side']}")
    if f["blocked"] is not None:
        parts.append(f"obstacle {distance_bracket(f['blocked']['distance'])} ahead")
    if f["lead"] is not None:
        lead = f["lead"]
        state = "stopped" if lead["stopped"] else ("braking" if lead["braking"] else "moving steadily")
        parts.append(f"lead {lead['category']} {distance_bracket(lead['distance'])} ahead, {state}")
    if not parts:
        return "No target needs a reaction."
    s = "; ".join(parts[:2])
    return s[0].upper() + s[1:] + "."


def fact_line(f: dict[str, Any]) -> str:
    """The perception facts both CoTs open with, in the stage-1 questions' order: light, pedestrian, lead vehicle
    (its distance and brake lights), lane, road. Each is a binary or few-way choice whose common answer ("none", "clear",
    "straight") is what a model that cannot yet see the fact writes.

    Why (generator 1.3; docs/EXPERIMENTS.md, "Facts first"): without it, the CoT's first words chose among 16 cues,
    and a model unsure of the image named a hazard that was not there. On a free road the tiny demo's short-only row
    wrote "A pedestrian is crossing" or "A stopped construction vehicle blocks my lane" and planned a stop. With the
    facts first it writes each fact the way stage-1 taught it to answer the same question."""
    light = f["light"]
    ped, lead, blocked = f["pedestrian"], f["lead"], f["blocked"]
    parts = [
        f"Light: {light['state']}, {distance_bracket(light['distance'])} ahead." if light else "Light: none.",
        f"Pedestrian: {distance_bracket(ped['distance'])} ahead {ped['side']}." if ped else "Pedestrian: none.",
    ]
    if lead is None:
        parts.append("Lead: none.")
    else:  # brake lights are what the image shows, as the stage-1 brake question asks
        parts.append(f"Lead: {distance_bracket(lead['distance'])} ahead{', braking' if lead['braking'] else ''}.")
    parts.append(f"Lane: blocked {distance_bracket(blocked['distance'])} ahead." if blocked else "Lane: clear.")
    parts.append("Road: straight." if f["bend"] == "straight" else f"Road: bends {f['bend']}.")
    return " ".join(parts)


FACT_KEYS = ("Light", "Pedestrian", "Lead", "Lane", "Road")  # the clauses of `fact_line`, in its order


def parse_fact_line(text: str) -> list[tuple[str, str]]:
    """The (key, value) clauses a CoT opens with, in order, up to len(FACT_KEYS) of them; it stops at the first
    sentence that is not "Key: value." ("Light: red, 25 to 50 m ahead. Pedestrian: none. ..." ->
    [("Light", "red, 25 to 50 m ahead"), ("Pedestrian", "none"), ...]). A </think> ends the line, so a reasoning
    that is the fact line alone reads as the line."""
    out = []
    for clause in text.removeprefix("<think>").split("</think>")[0].split(". ")[: len(FACT_KEYS)]:
        key, sep, value = clause.partition(": ")
        if not sep or not key or " " in key:
            break
        out.append((key, value.rstrip(".")))
    return out


def cot_mode_of(think: str | None) -> str | None:
    """"long" when the reasoning walks the long CoT's domains (it names the first, "Traffic knowledge:"), "short"
    for any other reasoning, None without reasoning."""
    if think is None:
        return None
    return "long" if LONG_LABELS[0] in think else "short"


def long_cot(f: dict[str, Any], rng: np.random.Generator) -> str:
    """The fact line, five labelled domain sentences in LONG_LABELS order, then the decision line."""
    know = _pick(rng, KNOWLEDGE[f["cue"]])
    cue = _cue_sentence(f)
    decide = f"{cue[0].upper()}{cue[1:]}, so I {_decision_phrase(f)}."
    body = [know, _elements(f, rng), _graph(f), _targets(f), decide]
    domains = " ".join(f"{label} {text}" for label, text in zip(LONG_LABELS, body))
    return f"{fact_line(f)} {domains} {format_decision(f['meta_action'])}"


def short_cot(f: dict[str, Any], rng: np.random.Generator) -> str:
    """The fact line, one sentence naming the decisive cue and the action under the long CoT's last label
    ("Ego decision: The light ahead is red, so I slow to a stop."), then the decision line.

    Why the label (generator 1.4): the first word after the fact line chooses the CoT's mode. The long CoT's is its
    label, one token; without a label of its own the short CoT's first word ("The", "A", "I", "Nothing") also began
    the cue, so it chose the mode and the cue at once. GRPO with advantages taken within each mode then still
    pushed towards the short mode: rewarding the better cue opening raises the log-sum-exp of the short openings,
    and nothing moves the long one. On the branch alone (free logits, p(long) 0.5, a reward only for the cue),
    200 within-mode steps moved p(long) to 0.26, and with a label for each mode not at all
    (tests/test_strata_branch.py). Now each mode opens with one label token, and the cue is chosen after it. In the
    demo's model the push stayed (docs/EXPERIMENTS.md, "The branch token"): the label removes this cause, not every one."""
    cue = _cue_sentence(f)
    return (f"{fact_line(f)} {LONG_LABELS[-1]} {cue[0].upper()}{cue[1:]}, so I {_decision_phrase(f)}. "
            f"{format_decision(f['meta_action'])}")


def _qa_light(f, rng):
    q = _pick(rng, ["What colour is the traffic light ahead?", "Which signal does the traffic light show?",
                    "Is the light ahead red, yellow or green?"])
    a = f"It is {f['light']['state']}." if f["light"] else "There is no traffic light ahead."
    return "element recognition", q, a


def _qa_ped(f, rng):
    q = _pick(rng, ["Is there a pedestrian in the road?", "Is anyone walking on the road ahead?",
                    "Does a pedestrian block the way ahead?"])
    p = f["pedestrian"]
    a = f"Yes, {distance_bracket(p['distance'])} ahead {p['side']}." if p else "No, the road is free of pedestrians."
    return "element recognition", q, a


def _qa_lead(f, rng):
    q = _pick(rng, ["How far ahead is the vehicle in your lane?", "What is the distance to the lead vehicle?",
                    "How big is the gap to the car in front?"])
    lead = f["lead"]
    if lead is None:
        return "target attributes", q, "There is no vehicle ahead in my lane."
    return "target attributes", q, f"It is {distance_bracket(lead['distance'])} ahead."


def _qa_braking(f, rng):
    q = _pick(rng, ["Is the vehicle ahead braking?", "Are the brake lights of the lead vehicle on?"])
    lead = f["lead"]
    if lead is None:
        return "target attributes", q, "There is no vehicle ahead in my lane."
    return "target attributes", q, ("Yes, its brake lights are on." if lead["braking"] else "No, it is not braking.")


def _qa_blocked(f, rng):
    q = _pick(rng, ["Is your lane blocked ahead?", "Is there a stopped obstacle in your lane?",
                    "Can you continue in your lane?"])
    b = f["blocked"]
    yes = q != "Can you continue in your lane?"
    if b:
        cat = b["category"].replace("_", " ")
        a = (f"Yes, a stopped {cat} {distance_bracket(b['distance'])} ahead." if yes
             else f"No, a stopped {cat} blocks it.")
    else:
        a = "No, the lane is clear." if yes else "Yes, the lane is clear."
    return "traffic graph", q, a


def _qa_bend(f, rng):
    q = _pick(rng, ["Which way does the road bend ahead?", "Does the road ahead curve?", "Is the road ahead straight?"])
    a = "It runs straight." if f["bend"] == "straight" else f"It bends to the {f['bend']}."
    return "traffic graph", q, a


def _qa_knowledge(f, rng):
    q = _pick(rng, ["What rule applies to the situation ahead?", "Which traffic rule matters here?"])
    return "traffic knowledge", q, _pick(rng, KNOWLEDGE[f["cue"]])


def _qa_decision(f, rng):
    q = _pick(rng, ["What should the ego vehicle do next?", "What is the right action now?"])
    return "ego decision", q, f"{_decision_phrase(f)[0].upper()}{_decision_phrase(f)[1:]}. {format_decision(f['meta_action'])}"


PERCEPTION_QA = (_qa_light, _qa_ped, _qa_lead, _qa_braking, _qa_blocked, _qa_bend)


def qa_pairs(f: dict[str, Any], rng: np.random.Generator) -> list[dict[str, str]]:
    """The six perception questions in a fixed order (light, pedestrian, lead distance, its brake lights, lane
    blocked, bend), the traffic-knowledge question half the time, then the decision question: 7-8 pairs.

    Every scene gets the same questions, so a question never gives its answer away ("Are the brake lights of the
    lead vehicle on?" would say that there is a lead vehicle) and only the images can answer it. The order is fixed
    so that in a packed turn the k-th answer is always about the same thing and a small model need not first find
    which question it answers. Measured on the tiny preset (packed stage-1, 100 val scenes): with the scene's own
    cue asked first, 200 steps scored 54 % exact answers with blank images against 55 % with the real ones."""
    gens = list(PERCEPTION_QA) + ([_qa_knowledge] if rng.random() < 0.5 else []) + [_qa_decision]
    out = []
    for gen in gens:
        domain, q, a = gen(f, rng)
        out.append({"domain": domain, "q": q, "a": a})
    return out
