"""Stage 0 for a model trained from scratch: the vision encoder learns to detect what the perception questions ask.

`drive-r1 train sft` with `stage = "vision"`. Not a step of the paper, which starts from a pretrained InternVL2: it
stands in for the pretraining a released InternViT brings. Every question of the training QA with a small answer
set (at most `max_answers` distinct answers, asked at least `min_count` times; its phrasings merged) becomes a
classification task, and one linear detector per answer scores every image token; a question's logits are the
maximum over the sample's image tokens (all cameras). The ViT and its projector (`mlp1`) train; the LM does not.
The detectors are thrown away afterwards: what stays is a vision encoder whose tokens say "a braking vehicle is
here".

Why a maximum over tokens: it makes each fact a feature of the token where it is seen, which the LM can then find by
content, as it finds a red light. Pooling by mean or by a learnt attention query left the ViT reading only the light
after 400 steps, like stage-1 alone; a linear head on the flattened tokens read the facts too, but as positions, not
as content.

Why phrasings are merged (`detector_tasks(merge=True)`): measured on the tiny preset (200 val scenes, exact answers
of the stage-1 model with this encoder frozen; always-most-common-answer rate in brackets), one task per question
text and 600 stage-1 steps read the light at 99 % (62 %) but the brake lights at 62 % (70 %) and the gap to the car in
front at 65 % (66 %); with phrasings merged, 400 stage-1 steps read 97, 84 and 79 %, and 81 % of all answers exactly
(against 74 %). Stage-1 alone, 200 steps, read only the light (78 %).
"""

from __future__ import annotations

import math
import random
import time
from collections import Counter
from dataclasses import dataclass
from typing import Sequence

import torch
from torch import nn

from data.schema import PlanningSample
from grpo_core.config import SFTConfig
from grpo_core.dist import DistEnv, reduce_sums, shard_range
from grpo_core.train_common import (
    autocast,
    build_optimizer,
    build_scheduler,
    guarded_update,
    maybe_save,
    start_run,
    stream_take,
    trainable_params,
)
from vlm import VLM


@dataclass(frozen=True)
class DetectorTasks:
    """The classification tasks of stage 0: each task is one or more phrasings of a question, with its answers in a
    fixed order."""

    questions: tuple[tuple[str, ...], ...]  # per task, its phrasings (question texts)
    answers: tuple[tuple[str, ...], ...]  # per task

    @property
    def offsets(self) -> list[int]:
        """Index of each task's first class in the flat class axis, then the total."""
        out = [0]
        for a in self.answers:
            out.append(out[-1] + len(a))
        return out

    def task_of(self) -> dict[str, int]:
        """{question text: task index}."""
        return {q: i for i, qs in enumerate(self.questions) for q in qs}

    def labels(self, sample: PlanningSample, task_of: dict[str, int] | None = None) -> list[tuple[int, int]]:
        """[(task index, flat class index)] for the sample's QA pairs that are tasks with a known answer."""
        qi = self.task_of() if task_of is None else task_of
        off = self.offsets
        out = []
        for qa in sample.qa:
            i = qi.get(qa["q"])
            if i is not None and qa["a"] in self.answers[i]:
                out.append((i, off[i] + self.answers[i].index(qa["a"])))
        return out


def detector_tasks(samples: Sequence[PlanningSample], max_answers: int = 32, min_count: int = 20,
                   merge: bool = True) -> DetectorTasks:
    """Question texts asked at least `min_count` times with at most `max_answers` distinct answers.

    With `merge`, phrasings of one question become one task: question texts of the same domain with the same answer
    set that are never asked in the same sample (a scene asks each fact once; two facts that share an answer set,
    yes / no say, are asked side by side). Tasks are sorted by their first phrasing."""
    answers: dict[str, Counter] = {}
    domain: dict[str, str] = {}
    for s in samples:
        for qa in s.qa:
            answers.setdefault(qa["q"], Counter())[qa["a"]] += 1
            domain.setdefault(qa["q"], qa.get("domain", ""))
    keep = sorted(q for q, c in answers.items() if sum(c.values()) >= min_count and len(c) <= max_answers)
    groups: list[list[str]] = []
    if merge:
        asked_with: dict[str, set[str]] = {q: set() for q in keep}
        for s in samples:
            qs = [qa["q"] for qa in s.qa if qa["q"] in asked_with]
            for q in qs:
                asked_with[q].update(qs)
        by_key: dict[tuple[str, frozenset], list[list[str]]] = {}
        for q in keep:
            cands = by_key.setdefault((domain[q], frozenset(answers[q])), [])
            home = next((g for g in cands if not any(o in asked_with[q] for o in g)), None)
            if home is None:
                cands.append([q])
                groups.append(cands[-1])
            else:
                home.append(q)
    else:
        groups = [[q] for q in keep]
    return DetectorTasks(tuple(tuple(g) for g in groups),
                         tuple(tuple(sorted(set().union(*(answers[q] for q in g)))) for g in groups))


class TokenDetectors(nn.Module):
    """One linear detector per answer on every image token; a sample's logit is the maximum over its tokens."""

    def __init__(self, hidden: int, n_classes: int, seed: int = 0) -> None:
        super().__init__()
        self.proj = nn.Linear(hidden, n_classes)
        with torch.no_grad():  # from its own generator: torch's global one is seeded afresh in every process
            self.proj.weight.normal_(0.0, 0.02, generator=torch.Generator().manual_seed(seed))
            self.proj.bias.zero_()

    def forward(self, tokens: torch.Tensor) -> torch.Tensor:
        """tokens [B, T, H] (all image tokens of a sample, cameras concatenated) -> logits [B, C]."""
        return self.proj(tokens).amax(dim=1)


def _pair_logits(logits: torch.Tensor, rows: torch.Tensor, questions: torch.Tensor,
                 offsets: Sequence[int]) -> torch.Tensor:
    """logits [B, C] flat over all tasks' classes -> [P, C] per (sample, task) pair, -inf outside the task's classes."""
    c = logits.shape[1]
    cls = torch.arange(c, device=logits.device)
    lo = torch.as_tensor(offsets[:-1], device=logits.device)[questions]  # [P]
    hi = torch.as_tensor(offsets[1:], device=logits.device)[questions]
    inside = (cls[None, :] >= lo[:, None]) & (cls[None, :] < hi[:, None])  # [P, C]
    return logits[rows].float().masked_fill(~inside, -math.inf)


def detector_loss(logits: torch.Tensor, rows: torch.Tensor, questions: torch.Tensor, targets: torch.Tensor,
                  offsets: Sequence[int], class_weight: torch.Tensor | None = None,
                  pair_weight: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Summed cross-entropy of each (sample, task) pair over that task's classes only (each pair weighted by
    `pair_weight` [P] when given, else by `class_weight` [C] of its target when given), and the count of pairs
    whose arg-max is right.

    logits [B, C] flat over all tasks' classes; rows, questions, targets [P]: the pair's sample row, task index and
    flat target class; offsets [Q + 1] from DetectorTasks.offsets."""
    z = _pair_logits(logits, rows, questions, offsets)  # [P, C]
    ce = nn.functional.cross_entropy(z, targets, reduction="none")  # [P]
    if pair_weight is not None:
        loss = (ce * pair_weight).sum()
    else:
        loss = (ce * class_weight[targets]).sum() if class_weight is not None else ce.sum()
    right = (z.argmax(dim=1) == targets).sum()
    return loss, right


def balance_weights(counts: Sequence[int], offsets: Sequence[int], power: float) -> torch.Tensor:
    """[C] float32 per-class loss weights, count^-power within each task, scaled so that the task's pairs keep their
    total weight (a task's mean weight per pair stays 1). power 0: every weight 1; power 1: every answer of a task
    weighs as much in total as every other. Answers never seen get weight 0 (no pair has them).

    Why: most facts are rare (a pedestrian in the road in 8 % of scenes, a blocked lane in 17 %). Unweighted, 300
    stage-0 steps answered "no" for both as often as the always-mode rate (91.5 % and 82.8 %): the ViT read neither."""
    n = torch.as_tensor(counts, dtype=torch.float64)
    w = torch.where(n > 0, n.clamp(min=1.0) ** -power, torch.zeros_like(n))
    for a, b in zip(offsets[:-1], offsets[1:]):
        tot = float((n[a:b] * w[a:b]).sum())
        if tot > 0:
            w[a:b] *= float(n[a:b].sum()) / tot
    return w.float()


def answer_weights(samples: Sequence[PlanningSample], power: float) -> dict[tuple[str, str], float]:
    """{(question text, answer): loss weight} for the QA pairs of `samples` that belong to a `detector_tasks` task:
    `balance_weights` over the task's answers, so a task's pairs keep their total weight. Pairs not listed (free
    text, rare questions) weigh 1. Used by stage-1 (`qa_balance`): the LM must learn to *say* the rare facts too."""
    tasks = detector_tasks(samples)
    task_of, offsets = tasks.task_of(), tasks.offsets
    w = class_weights(tasks, [tasks.labels(s, task_of) for s in samples], power).tolist()
    return {(q, a): w[offsets[i] + k] for i, qs in enumerate(tasks.questions) for q in qs
            for k, a in enumerate(tasks.answers[i])}


def answer_priors(tasks: DetectorTasks, labels: Sequence[list[tuple[int, int]]]) -> torch.Tensor:
    """[C] float32: each answer's share of its task's pairs in `labels` (each task's entries sum to 1, or are all 0
    for a task never asked). A blank image's target in stage 0: it shows no evidence for any answer, so the
    detectors should score each as often as it comes up (`vision_train`'s `blank`)."""
    counts = torch.zeros(tasks.offsets[-1], dtype=torch.float64)
    for lab in labels:
        for _, t in lab:
            counts[t] += 1
    for a, b in zip(tasks.offsets[:-1], tasks.offsets[1:]):
        tot = float(counts[a:b].sum())
        if tot > 0:
            counts[a:b] /= tot
    return counts.float()


def blank_pairs(tasks: DetectorTasks, priors: torch.Tensor, row: int) -> list[tuple[int, int, int, float]]:
    """[(row, task, flat class, weight)] for a blank image in batch row `row`: every task, every answer with a
    nonzero prior, weighted by it: summed, the cross-entropy of each task's logits against its answer prior."""
    off = tasks.offsets
    return [(row, q, t, float(priors[t])) for q in range(len(tasks.questions))
            for t in range(off[q], off[q + 1]) if priors[t] > 0]


def class_weights(tasks: DetectorTasks, labels: Sequence[list[tuple[int, int]]], power: float) -> torch.Tensor:
    """[C] `balance_weights` of the flat classes, counted over each sample's `DetectorTasks.labels`."""
    counts = Counter(t for lab in labels for _, t in lab)
    return balance_weights([counts[c] for c in range(tasks.offsets[-1])], tasks.offsets, power)


class VisionStage(nn.Module):
    """What stage 0 trains: the VLM's vision encoder and projector (shared, not copied) and the detectors."""

    def __init__(self, model: VLM, n_classes: int, seed: int = 0) -> None:
        super().__init__()
        if model.vision_model is None:
            raise ValueError("stage = 'vision' needs a model with a vision encoder")
        self.vision_model = model.vision_model
        self.mlp1 = model.mlp1
        self.detectors = TokenDetectors(model.cfg.lm.hidden_size, n_classes, seed)
        self._model = [model]  # not a submodule: the LM stays out of the optimizer and the checkpoint

    def forward(self, pixel_values: torch.Tensor, n_images: int) -> torch.Tensor:
        """pixel_values [B * n_images, 3, S, S] -> detector logits [B, C]."""
        feats = self.mlp1(self._model[0].vit_features(pixel_values))  # [B * n, t, H]
        return self.detectors(feats.reshape(-1, n_images * feats.shape[1], feats.shape[2]))


def vision_train(model: VLM, samples: Sequence[PlanningSample], pixels, tasks: DetectorTasks, cfg: SFTConfig,
                 env: DistEnv, val: Sequence[PlanningSample] = (), balance: float = 0.0,
                 blank: float = 0.0) -> list[dict[str, float]]:
    """Train the vision encoder of `model` on the detector tasks. `pixels(sample)` gives [n_cameras, 3, S, S].
    `balance`: the power of `balance_weights` (0: plain cross-entropy). `blank`: the share of samples (a fixed set,
    drawn as the SFT stages' image_dropout draws it, from cfg.seed and the sample id) shown blank images (zeros, the
    ImageNet mean after normalisation), every task's target then its answer prior (`answer_priors`): a blank image
    says nothing. On a ViT never shown one, the demo's stage-1 model read a blank image as a stopped obstacle; with
    it, as no evidence, though the ViT then lost the real obstacles (docs/EXPERIMENTS.md, "Blank images and a
    blocked lane"; off in every preset).

    Returns the per-step metrics (reduced over ranks); with `val`, the last step's metrics also hold the detector
    accuracy on it (`val/accuracy`), the always-most-common-answer rate (`val/always_mode`) and a blank image's KL
    to the answer priors (`val/blank_kl`, `blank_kl`)."""
    cfg.validate()
    task_of = tasks.task_of()
    labelled = [(s, tasks.labels(s, task_of)) for s in samples]
    labelled = [(s, lab) for s, lab in labelled if lab]
    if not labelled:
        raise ValueError("no training sample has a QA pair that is a detector task")
    n_images = len(labelled[0][0].images)
    for s in [s for s, _ in labelled] + list(val):
        if len(s.images) != n_images or n_images == 0:
            raise ValueError(f"stage 'vision': sample {s.id} has {len(s.images)} camera images, sample "
                             f"{labelled[0][0].id} has {n_images}; every sample needs the same cameras (at least one)")
    lm_grad = [p.requires_grad for p in model.language_model.parameters()]
    for p in model.language_model.parameters():
        p.requires_grad_(False)
    stage = VisionStage(model, tasks.offsets[-1], cfg.seed).to(model.output_embedding().device)
    device = model.output_embedding().device
    params = trainable_params(stage)
    optimizer = build_optimizer(stage, cfg)
    scheduler = build_scheduler(optimizer, cfg, cfg.steps)
    run = start_run(env, cfg, stage, optimizer, scheduler, None)
    lo, hi = shard_range(cfg.batch_size, env)
    offsets = tasks.offsets
    class_weight = class_weights(tasks, [lab for _, lab in labelled], balance).to(device)
    priors = answer_priors(tasks, [lab for _, lab in labelled])
    blanked = {s.id for s, _ in labelled if blank and random.Random(f"{cfg.seed}:{s.id}").random() < blank}
    size = model.cfg.vision.image_size
    blank_px = torch.zeros(n_images, 3, size, size)  # one tile a camera in stage 0; no file read
    per_blank = float(priors.sum())  # the tasks with a prior: each task's priors sum to 1
    history: list[dict[str, float]] = []

    def n_pairs_of(items) -> float:  # a blank sample counts once per task it has targets for (they sum to 1)
        return sum(per_blank if s.id in blanked else len(lab) for s, lab in items)

    def batch(items):
        """Pixels, the real pairs (rows, tasks, targets) and the blank pairs (rows, tasks, targets, weights)."""
        real: list[tuple] = []
        soft: list[tuple] = []
        for r, (s, lab) in enumerate(items):
            if s.id in blanked:
                soft += blank_pairs(tasks, priors, r)
            else:
                real += [(r, q, t) for q, t in lab]
        px = torch.cat([blank_px if s.id in blanked else pixels(s) for s, _ in items]).to(device)

        def columns(pairs, dtypes):  # [(a, b, ...)] -> [tensor of the a's, of the b's, ...]
            return [torch.tensor([p[i] for p in pairs], dtype=d, device=device) for i, d in enumerate(dtypes)]

        return px, columns(real, [torch.long] * 3), columns(soft, [torch.long] * 3 + [torch.float32])

    stage.train()
    while run.step < cfg.steps:
        t0 = time.perf_counter()
        order = stream_take(len(labelled), run.cursor, cfg.batch_size, cfg.seed)[lo:hi]
        items = [labelled[i] for i in order]
        counted = reduce_sums(env, {"pairs": n_pairs_of(items),
                                    "real": sum(len(lab) for s, lab in items if s.id not in blanked)})
        n_pairs = counted["pairs"]
        loss_sum = right_sum = 0.0
        for k in range(0, len(items), cfg.micro_batch_size):
            px, (rows, qs, ts), (b_rows, b_qs, b_ts, b_w) = batch(items[k : k + cfg.micro_batch_size])
            with autocast(device, cfg.bf16):
                logits = stage(px, n_images)
            loss, right = detector_loss(logits, rows, qs, ts, offsets, class_weight)
            if len(b_rows):
                loss = loss + detector_loss(logits, b_rows, b_qs, b_ts, offsets, pair_weight=b_w)[0]
            (loss / n_pairs).backward()
            loss_sum += float(loss.detach())
            right_sum += float(right)
        lr = optimizer.param_groups[0]["lr"]
        norm, skipped = guarded_update(env, params, optimizer, scheduler, cfg, not math.isfinite(loss_sum))
        run.guard.record(skipped, run.step + 1)
        r = reduce_sums(env, {"loss": loss_sum, "right": right_sum})
        dt = time.perf_counter() - t0
        metrics = {"train/loss": r["loss"] / max(n_pairs, 1.0),
                   "train/accuracy": r["right"] / max(counted["real"], 1.0),  # of the real images' pairs
                   "train/pairs": n_pairs, "train/grad_norm": norm, "train/lr": lr, "train/skipped": float(skipped),
                   "perf/step_s": dt}
        run.step += 1
        run.cursor += cfg.batch_size
        if run.step == cfg.steps and val:
            metrics.update(detector_accuracy(stage, val, pixels, tasks, n_images, cfg))
            metrics["val/blank_kl"] = blank_kl(stage, blank_px, tasks, priors, n_images, cfg)
        run.logger.log(run.step, metrics)
        history.append(metrics)
        maybe_save(run, stage, optimizer, scheduler, None)
    run.logger.close()
    for p, g in zip(model.language_model.parameters(), lm_grad):  # the caller's model as it was given, LM-wise
        p.requires_grad_(g)
    return history


def blank_kl(stage: VisionStage, blank_pixels: torch.Tensor, tasks: DetectorTasks, priors: torch.Tensor,
             n_images: int, cfg: SFTConfig) -> float:
    """Mean over the tasks asked in training of KL(answer prior || the detectors' softmax on a blank image), nats:
    0 when a blank image reads as no evidence, large when it reads as some answer (an obstacle, say)."""
    device = stage.detectors.proj.weight.device
    stage.eval()
    with torch.no_grad(), autocast(device, cfg.bf16):
        logits = stage(blank_pixels.to(device), n_images)[0].float().cpu()  # [C]
    stage.train()
    kls = []
    for a, b in zip(tasks.offsets[:-1], tasks.offsets[1:]):
        p = priors[a:b]
        if float(p.sum()) > 0:
            logq = torch.log_softmax(logits[a:b], 0)
            kls.append(float((p * (torch.log(p.clamp(min=1e-12)) - logq)).sum()))  # 0 log 0 = 0
    return sum(kls) / max(len(kls), 1)


def detector_accuracy(stage: VisionStage, samples, pixels, tasks: DetectorTasks, n_images: int, cfg: SFTConfig,
                      chunk: int = 64) -> dict[str, float]:
    """The detectors' exact answers on `samples` against always giving the most common one: overall
    (`val/accuracy`, `val/always_mode`) and per task (`val/accuracy/<first phrasing>`, `val/always_mode/<...>`, and
    `val/balanced/<...>`, the mean recall over the task's answers)."""
    device = stage.detectors.proj.weight.device
    offsets = tasks.offsets
    task_of = tasks.task_of()
    right: Counter = Counter()
    right_cls: Counter = Counter()  # (task, class) -> right
    counts: dict[int, Counter] = {}
    stage.eval()
    with torch.no_grad():
        for k in range(0, len(samples), chunk):
            part = [(s, tasks.labels(s, task_of)) for s in samples[k : k + chunk]]
            part = [(s, lab) for s, lab in part if lab]
            if not part:
                continue
            px = torch.cat([pixels(s) for s, _ in part]).to(device)
            with autocast(device, cfg.bf16):
                logits = stage(px, n_images)
            rows, qs, ts = zip(*[(r, q, t) for r, (_, lab) in enumerate(part) for q, t in lab])
            z = _pair_logits(logits, torch.tensor(rows, device=device), torch.tensor(qs, device=device), offsets)
            hit = (z.argmax(dim=1).cpu() == torch.tensor(ts)).tolist()
            for q, t, h in zip(qs, ts, hit):
                right[q] += h
                right_cls[q, t] += h
                counts.setdefault(q, Counter())[t] += 1
    stage.train()
    n = sum(sum(c.values()) for c in counts.values())
    out = {"val/accuracy": sum(right.values()) / max(n, 1),
           "val/always_mode": sum(c.most_common(1)[0][1] for c in counts.values()) / max(n, 1)}
    for q in sorted(counts):
        m = sum(counts[q].values())
        out[f"val/accuracy/{tasks.questions[q][0]}"] = right[q] / m
        out[f"val/always_mode/{tasks.questions[q][0]}"] = counts[q].most_common(1)[0][1] / m
        # mean recall over the answers seen: always giving one answer of K scores 1 / K here
        recall = [right_cls[q, t] / c for t, c in counts[q].items()]
        out[f"val/balanced/{tasks.questions[q][0]}"] = sum(recall) / len(recall)
    return out
