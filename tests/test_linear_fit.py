"""The least-squares planners of the results table: the fact line read back, an exactly linear world recovered,
masked steps ignored, and the facts worth something on the built-in world."""

import copy

import numpy as np
import pytest

from data.baselines import FIT_SETS, l2_stp3, linear_fit_plans, reference_facts
from data.cot import FACT_KEYS, fact_line
from data.world import synth_sample


@pytest.fixture(scope="module")
def world():
    return [synth_sample(5, "train", i, cameras=()) for i in range(300)]


def test_reference_facts_read_back_the_fact_line(world):
    for w in world[:50]:
        facts = reference_facts(w.sample)
        assert " ".join(f"{k}: {v}." for k, v in facts.items()) == fact_line(w.facts)
    assert tuple(reference_facts(world[0].sample)) == FACT_KEYS == list(FIT_SETS.values())[-1]
    bare = copy.deepcopy(world[0].sample)
    bare.cot = {}
    assert reference_facts(bare) is None
    assert linear_fit_plans([bare], [world[1].sample], FACT_KEYS) is None


def _linear_world(samples, rng):
    """Futures that are exactly linear in the fit's features: speed x step, halved when the light is red; masked
    steps (some of the scenes without a red light) hold junk."""
    out = []
    for s in samples:
        s = copy.deepcopy(s)
        v = s.ego_status["speed"]
        red = reference_facts(s)["Light"].startswith("red")
        s.future = [[0.5 * (k + 1) * v * (0.5 if red else 1.0), 0.1 * k] for k in range(6)]
        s.future_mask = [1] * 6
        if not red and rng.random() < 0.3:
            s.future_mask[5] = 0
            s.future[5] = [1e3, -1e3]
        out.append(s)
    return out


def test_an_exactly_linear_world_is_recovered_and_needs_its_fact(world):
    rng = np.random.default_rng(0)
    data = _linear_world([w.sample for w in world], rng)
    train, val = data[:200], data[200:]
    assert any(reference_facts(s)["Light"].startswith("red") for s in val)
    gt = np.array([s.future for s in val])
    mask = np.array([s.future_mask for s in val])
    with_light = linear_fit_plans(train, val, ("Light",), ridge=1e-9)
    pred = np.array([with_light[s.id] for s in val])
    err = np.abs((pred - gt) * mask[..., None])  # [M, 6, 2]; a red light moves the last step by 8-19 m
    assert err.mean() < 1e-3 and err.max() < 0.1  # the masked junk (1e3) did not pull the fit
    without = linear_fit_plans(train, val, ())
    assert l2_stp3(np.array([without[s.id] for s in val]), gt, mask)["avg"] > 0.3  # the light is needed


def test_facts_lower_the_error_on_the_built_in_world(world):
    train, val = [w.sample for w in world[:220]], [w.sample for w in world[220:]]
    gt, mask = np.array([s.future for s in val]), np.array([s.future_mask for s in val])
    err = [l2_stp3(np.array([p[s.id] for s in val]), gt, mask)["avg"]
           for p in (linear_fit_plans(train, val, keys) for keys in ((), ("Light", "Lead", "Road"), FACT_KEYS))]
    assert err[0] > err[1] > err[2]  # history alone is not enough; every fact helps
