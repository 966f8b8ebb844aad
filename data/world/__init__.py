"""The built-in synthetic driving world: scenario sampling, agent motion and the expert, cameras.

`synth_sample(seed, split, index, ...)` is the one entry point: a PlanningSample with CoT and QA, its PNG bytes per
camera, and the scene facts the text was written from. It is a pure function of its arguments.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import cot
from ..schema import PlanningSample
from .generate import WorldSample, generate
from .render import CAMERAS, render_cameras

# 1.1: BEV zoomed in sideways, larger light cues; one QA set for all. 1.2: one phrasing per CoT cue (data.cot)
# 1.3: both CoTs open with the perception facts (data.cot.fact_line)
# 1.4: the short CoT's decision sentence opens with the label "Ego decision:", so each mode opens with one label
GENERATOR_VERSION = "1.4.0"
SPLIT_IDS = {"train": 0, "val": 1}  # separate random streams, so val never repeats a train scene


@dataclass
class SynthSample:
    sample: PlanningSample
    images: dict[str, bytes]  # camera -> PNG bytes
    facts: dict[str, Any]
    world: WorldSample


def sample_id(split: str, index: int, seed: int = 0) -> str:
    """`synth-val-000007`; another world seed names itself (`synth-s1-val-000007`), so predictions of one seed's
    scenes never match another's by id."""
    return f"synth-{split}-{index:06d}" if seed == 0 else f"synth-s{seed}-{split}-{index:06d}"


def synth_sample(seed: int, split: str, index: int, cameras: tuple[str, ...] = CAMERAS, image_size: int = 112,
                 kind: str | None = None) -> SynthSample:
    """Sample `index` of `split` for `seed`; independent of how many others are generated."""
    rng = np.random.default_rng([seed, SPLIT_IDS[split], index])
    sid = sample_id(split, index, seed)
    world = generate(rng, sid, kind)
    s, f = world.sample, world.facts
    s.images = [{"camera": cam, "path": f"images/{split}/{sid}_{cam}.png"} for cam in cameras]
    s.cot = {"short": cot.short_cot(f, rng), "long": cot.long_cot(f, rng)}
    s.qa = cot.qa_pairs(f, rng)
    images = render_cameras(world.scene, world.brake_lights, cameras, image_size) if cameras else {}
    return SynthSample(s, images, f, world)


__all__ = ["synth_sample", "SynthSample", "GENERATOR_VERSION", "CAMERAS", "sample_id", "SPLIT_IDS"]
