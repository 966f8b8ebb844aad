"""Stage 0 (`stage = "vision"`): the detector tasks, the loss against a slow reference, and a micro model that
learns a fact only its images show while its LM stays untouched."""

import math

import numpy as np
import pytest
import torch
from PIL import Image

from data.schema import PlanningSample
from drive_r1.recipes.common import ImageStore, ModelSection, build_or_load, completion_ids, qa_answer_text
from drive_r1.recipes.sft import qa_target
from drive_r1.recipes.vision import (
    DetectorTasks,
    TokenDetectors,
    answer_priors,
    answer_weights,
    balance_weights,
    blank_pairs,
    detector_loss,
    detector_tasks,
    vision_train,
)
from grpo_core.config import SFTConfig
from grpo_core.dist import init_distributed
from vlm.tokenizer import Tokenizer


def sample(sid, pairs, images=(), root=""):
    return PlanningSample(id=sid, scene=sid, images=list(images), ego_history=[[0.0, 0.0]] * 4,
                          ego_status={"speed": 1.0}, command="FORWARD", future=[[0.0, 0.0]] * 6,
                          future_mask=[1] * 6, meta_action={}, root=root,
                          qa=[{"domain": "element recognition", "q": q, "a": a} for q, a in pairs])


def test_detector_tasks_by_hand():
    samples = [sample("a", [("Light?", "red"), ("Free text?", "x1")]),
               sample("b", [("Light?", "green"), ("Free text?", "x2")]),
               sample("c", [("Light?", "red"), ("Rare?", "y"), ("Free text?", "x3")])]
    tasks = detector_tasks(samples, max_answers=2, min_count=2)
    # "Free text?" has 3 answers (> 2), "Rare?" is asked once (< 2)
    assert tasks.questions == (("Light?",),) and tasks.answers == (("green", "red"),)
    assert tasks.offsets == [0, 2]
    assert tasks.labels(samples[0]) == [(0, 1)] and tasks.labels(samples[1]) == [(0, 0)]
    assert tasks.labels(sample("d", [("Light?", "blue")])) == []  # an answer never seen in training
    two = detector_tasks(samples, max_answers=3, min_count=1)
    assert two.questions == (("Free text?",), ("Light?",), ("Rare?",)) and two.offsets == [0, 3, 5, 6]
    assert two.labels(samples[2]) == [(1, 4), (2, 5), (0, 2)]


def test_detector_tasks_merge_phrasings_not_facts():
    # "Light?" and "Signal?" phrase one fact: same domain, same answers, never asked together. "Ped?" and "Car?"
    # share the yes / no answers but are asked side by side, so they stay apart; "Bend?" is of another domain.
    pairs = [[("Light?", "red"), ("Ped?", "yes"), ("Car?", "no")], [("Signal?", "green"), ("Ped?", "no"), ("Car?", "yes")],
             [("Light?", "green"), ("Ped?", "no"), ("Car?", "no")], [("Signal?", "red"), ("Ped?", "yes"), ("Car?", "yes")]]
    samples = [sample(str(i), p) for i, p in enumerate(pairs)]
    samples[0].qa.append({"domain": "traffic graph", "q": "Bend?", "a": "yes"})
    samples[1].qa.append({"domain": "traffic graph", "q": "Bend?", "a": "no"})
    tasks = detector_tasks(samples, max_answers=2, min_count=1)
    assert tasks.questions == (("Bend?",), ("Car?",), ("Light?", "Signal?"), ("Ped?",))
    assert tasks.answers == (("no", "yes"), ("no", "yes"), ("green", "red"), ("no", "yes"))
    assert tasks.offsets == [0, 2, 4, 6, 8]
    assert tasks.labels(samples[1]) == [(2, 4), (3, 6), (1, 3), (0, 0)]
    apart = detector_tasks(samples, max_answers=2, min_count=1, merge=False)
    assert apart.questions == (("Bend?",), ("Car?",), ("Light?",), ("Ped?",), ("Signal?",))


def test_token_detectors_init_from_their_seed_not_the_global_generator():
    # torch's global generator starts from a fresh seed in every process; stage 0 was not reproducible until the
    # detectors drew from their own (two micro pipeline runs differed from the first stage-0 step).
    torch.manual_seed(1)
    a = TokenDetectors(hidden=8, n_classes=3, seed=5).proj.weight
    torch.manual_seed(2)
    b = TokenDetectors(hidden=8, n_classes=3, seed=5).proj.weight
    c = TokenDetectors(hidden=8, n_classes=3, seed=6).proj.weight
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_token_detectors_take_the_maximum_over_tokens():
    det = TokenDetectors(hidden=3, n_classes=2)
    with torch.no_grad():
        det.proj.weight.copy_(torch.tensor([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0]]))
        det.proj.bias.zero_()
    tokens = torch.tensor([[[0.5, 9.0, 2.0], [-1.0, 0.0, -3.0]]])  # [B=1, T=2, H=3]
    assert det(tokens).tolist() == [[0.5, 3.0]]


def test_detector_loss_matches_a_slow_reference():
    g = torch.Generator().manual_seed(0)
    offsets = [0, 4, 7, 9]  # three questions with 4, 3 and 2 classes
    logits = torch.randn(5, 9, generator=g) * 3
    rows = torch.tensor([0, 0, 1, 2, 3, 4, 4, 4])
    qs = torch.tensor([0, 2, 1, 0, 2, 0, 1, 2])
    ts = torch.tensor([offsets[q] + int(torch.randint(offsets[q + 1] - offsets[q], (1,), generator=g))
                       for q in qs.tolist()])
    loss, right = detector_loss(logits, rows, qs, ts, offsets)
    ref_loss, ref_right = 0.0, 0
    for r, q, t in zip(rows.tolist(), qs.tolist(), ts.tolist()):
        z = logits[r, offsets[q] : offsets[q + 1]]
        ref_loss -= float(torch.log_softmax(z, 0)[t - offsets[q]])
        ref_right += int(int(z.argmax()) == t - offsets[q])
    assert math.isclose(float(loss), ref_loss, rel_tol=1e-5)
    assert int(right) == ref_right
    w = torch.rand(9, generator=g) + 0.5
    weighted, right_w = detector_loss(logits, rows, qs, ts, offsets, w)
    ref_w = sum(-float(w[t]) * float(torch.log_softmax(logits[r, offsets[q] : offsets[q + 1]], 0)[t - offsets[q]])
                for r, q, t in zip(rows.tolist(), qs.tolist(), ts.tolist()))
    assert math.isclose(float(weighted), ref_w, rel_tol=1e-5) and int(right_w) == ref_right


def test_balance_weights_by_hand():
    counts, offsets = [90, 10, 50, 50, 0], [0, 2, 5]  # task 0: 90 / 10; task 1: 50 / 50 and an answer never seen
    assert balance_weights(counts, offsets, 0.0).tolist() == [1.0, 1.0, 1.0, 1.0, 0.0]
    # power 1: n * w is the same for every answer of a task, and the task's pairs keep their total weight
    assert torch.allclose(balance_weights(counts, offsets, 1.0), torch.tensor([50 / 90, 5.0, 1.0, 1.0, 0.0]))
    # power 0.5: w ~ [1 / sqrt(90), 1 / sqrt(10)], scaled so 90 w0 + 10 w1 = 100: [5 / 6, 5 / 2]
    assert torch.allclose(balance_weights(counts, offsets, 0.5), torch.tensor([5 / 6, 2.5, 1.0, 1.0, 0.0]))


@pytest.fixture(scope="module")
def colour_world(tmp_path_factory):
    """Solid red or green camera images; the question 'Colour?' is answerable only from them."""
    d = tmp_path_factory.mktemp("colours")
    rng = np.random.default_rng(0)
    samples = []
    for i in range(48):
        colour = ["red", "green"][i % 2]
        rgb = (220, 30, 30) if colour == "red" else (30, 200, 40)
        noise = rng.integers(-20, 20, (56, 56, 3))
        Image.fromarray(np.clip(np.array(rgb) + noise, 0, 255).astype(np.uint8)).save(d / f"{i}.png")
        samples.append(sample(f"s{i}", [("Colour?", colour)], [{"camera": "CAM_FRONT", "path": f"{i}.png"}],
                              root=str(d)))
    return samples


def test_vision_stage_learns_what_the_images_show_and_leaves_the_lm(colour_world):
    torch.manual_seed(0)
    model, _ = build_or_load(ModelSection(preset="micro", vocab_size=512), ["Colour? red green"] * 4)
    lm_before = {k: v.clone() for k, v in model.language_model.state_dict().items()}
    vit_before = {k: v.clone() for k, v in model.vision_model.state_dict().items()}
    tasks = detector_tasks(colour_world)
    cfg = SFTConfig(steps=30, batch_size=16, micro_batch_size=8, lr=3e-3, warmup_steps=2, progress=False)
    store = ImageStore(model.cfg.vision.image_size)
    history = vision_train(model, colour_world[:32], store.pixels, tasks, cfg, init_distributed("cpu"),
                           val=colour_world[32:])
    assert all(math.isfinite(h["train/loss"]) for h in history)
    assert history[-1]["train/loss"] < 0.5 * history[0]["train/loss"]
    assert history[-1]["val/always_mode"] == 0.5 and history[-1]["val/accuracy"] == 1.0
    assert all(torch.equal(v, lm_before[k]) for k, v in model.language_model.state_dict().items())
    assert all(p.requires_grad for p in model.language_model.parameters())  # handed back trainable
    assert any(not torch.equal(v, vit_before[k]) for k, v in model.vision_model.state_dict().items())


def test_answer_priors_and_blank_pairs_by_hand():
    tasks = DetectorTasks(questions=(("Colour?",), ("Big?",), ("Never asked?",)),
                          answers=(("green", "red"), ("no", "yes"), ("a", "b")))
    labels = [[(0, 1), (1, 2)], [(0, 1)], [(0, 0), (1, 2)], [(0, 1)]]  # red 3, green 1; "no" twice, "yes" never
    priors = answer_priors(tasks, labels)
    assert priors.tolist() == [0.25, 0.75, 1.0, 0.0, 0.0, 0.0]
    # every task asked in training, every answer it has seen, weighted by its prior
    assert blank_pairs(tasks, priors, 3) == [(3, 0, 0, 0.25), (3, 0, 1, 0.75), (3, 1, 2, 1.0)]


def blank_stage(colour_world, blank):
    """Stage 0 on 18 red and 6 green images (prior 0.75 / 0.25), `blank` of them shown blank."""
    torch.manual_seed(0)
    model, _ = build_or_load(ModelSection(preset="micro", vocab_size=512), ["Colour? red green"] * 4)
    red = [s for s in colour_world if s.qa[0]["a"] == "red"]
    green = [s for s in colour_world if s.qa[0]["a"] == "green"]
    cfg = SFTConfig(steps=40, batch_size=16, micro_batch_size=8, lr=3e-3, warmup_steps=2, progress=False)
    store = ImageStore(model.cfg.vision.image_size)
    return vision_train(model, red[:18] + green[:6], store.pixels, detector_tasks(colour_world), cfg,
                        init_distributed("cpu"), val=red[18:] + green[18:], blank=blank)[-1]


def test_a_blank_stage_reads_a_blank_image_as_the_answer_prior(colour_world):
    """With `blank`, a blank image's detector answers approach the answer prior (KL near 0) and the real images
    are still read; without it the blank image reads as one colour."""
    plain, blanked = blank_stage(colour_world, 0.0), blank_stage(colour_world, 0.5)
    assert plain["val/accuracy"] == 1.0 and blanked["val/accuracy"] == 1.0
    assert blanked["val/blank_kl"] < 0.05 < plain["val/blank_kl"], (blanked["val/blank_kl"], plain["val/blank_kl"])
    assert math.isfinite(blanked["train/loss"]) and 0.0 <= blanked["train/accuracy"] <= 1.0


def test_samples_with_different_cameras_are_an_error_naming_one(colour_world):
    model, _ = build_or_load(ModelSection(preset="micro", vocab_size=512), ["Colour? red green"] * 4)
    odd = sample("odd", [("Colour?", "red")], [], root="")
    cfg = SFTConfig(steps=1, batch_size=4, micro_batch_size=4, progress=False)
    store = ImageStore(model.cfg.vision.image_size)
    with pytest.raises(ValueError, match="sample odd has 0 camera images"):
        vision_train(model, colour_world[:4] + [odd], store.pixels, detector_tasks(colour_world), cfg,
                     init_distributed("cpu"))


def test_answer_weights_by_hand():
    # 40 asks of one fact (30 "No", 10 "Yes") and a free-text question (40 answers: not a task, weight 1)
    samples = [sample(f"s{i}", [("Is it raining?", "No" if i < 30 else "Yes"), ("Why?", f"reason {i}")])
               for i in range(40)]
    assert answer_weights(samples, 0.0) == {("Is it raining?", "No"): 1.0, ("Is it raining?", "Yes"): 1.0}
    w = answer_weights(samples, 1.0)  # n * w equal across answers, 30 w_no + 10 w_yes = 40
    assert w[("Is it raining?", "No")] == pytest.approx(2 / 3) and w[("Is it raining?", "Yes")] == pytest.approx(2.0)
    assert ("Why?", "reason 3") not in w


def test_qa_target_weighs_each_answer_line_by_its_pair():
    s = sample("s0", [("Is it raining?", "No, the sky is clear."), ("Is the road wet?", "Yes, it is wet.")])
    tok = Tokenizer.train_bpe([qa_answer_text(s)] * 4, vocab_size=300)
    ids, weights = qa_target(tok, s, {("Is the road wet?", "Yes, it is wet."): 3.0})
    assert ids == completion_ids(tok, qa_answer_text(s))  # the same target as without weights
    assert len(weights) == len(ids) and weights[-1] == 1.0  # end of turn
    heavy = tok.decode([i for i, w in zip(ids, weights) if w == 3.0])
    light = tok.decode([i for i, w in zip(ids[:-1], weights[:-1]) if w == 1.0])
    assert heavy == "2. Yes, it is wet." and light == "1. No, the sky is clear.\n"
