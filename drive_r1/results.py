"""The built-in world's version of the paper's Table 2, from a pipeline run's eval scores.

Rows: constant-velocity extrapolation; the history-only model (the no-CoT model with its images removed); no-CoT
SFT; RP-CoT SFT with long CoT only, short CoT only, and fast-and-slow; and fast-and-slow + GRPO. Every model row
also shows its L2 Avg without images and the visual-grounding gap (no-image minus image); every CoT row how often
its decision sentence names the reference's cue (`drive_r1.recipes.evaluate.reasoning_accuracy`), and, in a
table of its own, how often its opening fact line states each fact (`drive_r1.recipes.evaluate.fact_accuracy`).
"""

from __future__ import annotations

import json
from pathlib import Path

from data.baselines import FIT_SETS, constant_velocity, linear_fit_plans
from data.schema import read_samples
from rewards import RewardConfig
from rewards.cli import read_predictions, score_predictions
from rewards.compare import contrast, sample_scores

ROWS = (
    ("history-only (no-CoT, images removed)", "nocot", "no_image"),
    ("no-CoT SFT", "nocot", "image"),
    ("RP-CoT SFT, long only", "cot_long", "image"),
    ("RP-CoT SFT, short only", "cot_short", "image"),
    ("RP-CoT SFT, fast-and-slow", "cot_mix", "image"),
    ("fast-and-slow + GRPO (Drive-R1)", "grpo", "image"),
)


def _f(v: float | None, digits: int = 2) -> str:
    return "–" if v is None else f"{v:.{digits}f}"


def _pct(v: float | None) -> str:
    return "–" if v is None else f"{100 * v:.1f}%"


def _row(name: str, r: dict, no_image: dict | None) -> str:
    l2, col = r["l2"], r["collision"]
    cells = [name] + [_f(l2[k]) for k in ("1s", "2s", "3s", "avg")] + [_f(col[k]) for k in ("1s", "2s", "3s", "avg")]
    if no_image is not None:
        gap = None if l2["avg"] is None or no_image["l2"]["avg"] is None else no_image["l2"]["avg"] - l2["avg"]
        cells += [_f(no_image["l2"]["avg"]), "–" if gap is None else f"{gap:+.2f}"]
    else:
        cells += ["–", "–"]
    cells += [str(r["parse_failures"]), _f(r["rewards"].get("total"), 3) if "total" in r["rewards"] else "–"]
    cells.append(f"{100 * r['reasoning']['cue']:.0f}%" if "reasoning" in r else "–")
    return "| " + " | ".join(cells) + " |"


def fit_table(train: list, samples: list) -> list[str]:
    """The least-squares planners' lines (`data.baselines.linear_fit_plans`); none when the data has no fact line."""
    rows = []
    for name, keys in FIT_SETS.items():
        plans = linear_fit_plans(train, samples, keys)
        if plans is None:
            return []
        r = score_predictions(samples, plans)
        rows.append(f"| {name} | " + " | ".join(_f(r["l2"][k]) for k in ("1s", "2s", "3s", "avg"))
                    + f" | {_f(r['collision']['avg'])} |")
    return ["", f"What the world affords: ridge least-squares maps fitted on the {len(train)} training scenes. The "
                "fact rows read the generator's reference facts, which no model is given.", "",
            "| linear planner reading | L2 1s | L2 2s | L2 3s | L2 Avg | Col Avg |", "|---|---|---|---|---|---|", *rows]


def fact_lines(runs: Path) -> list[str]:
    """Each CoT row's fact line against the reference's, clause by clause, with the images
    (`drive_r1.recipes.evaluate.fact_accuracy`); nothing when no row reports one."""
    got = []
    for name, model, variant in ROWS:
        path = runs / "eval" / model / "scores.json"
        if path.is_file():
            facts = json.loads(path.read_text())[variant].get("facts")
            if facts is not None:
                got.append((name, facts))
    if not got:
        return []
    keys = list(got[0][1]["by_key"])

    def cells(by_key: dict, what: str) -> str:
        return " | ".join(_pct(by_key[k][what]) if k in by_key else "–" for k in keys)

    blind = " | ".join(_pct(1 / got[0][1]["by_key"][k]["values"]) if k in got[0][1]["by_key"] else "–" for k in keys)
    lines = ["", f"The CoT rows' opening fact lines on the same {got[0][1]['n']} val samples, with the images: the share "
                 "stated exactly, clause by clause, and the mean over each clause's values of the share of their "
                 "samples stated exactly (recall). A model blind to a fact scores at most the first row on both.", "",
             "| row | whole line | " + " | ".join(keys) + " | " + " | ".join(f"{k} recall" for k in keys) + " |",
             "|" + "---|" * (2 + 2 * len(keys)),
             f"| always the most common value | – | {cells(got[0][1]['by_key'], 'always_mode')} | {blind} |"]
    lines += [f"| {name} | {_pct(f['whole'])} | {cells(f['by_key'], 'exact')} | {cells(f['by_key'], 'recall')} |"
              for name, f in got]
    return lines


HELD_OUT = (("eval/reward_total", "reward (the run's terms)", 3), ("eval/paper_reward_total", "reward (T+F+R+M)", 3),
            ("eval/l2_avg", "L2 Avg (m)", 2), ("eval/collision_avg", "Col Avg (%)", 2),
            ("eval/sampled_reward_total", "sampled reward (the run's terms; `eval_samples` per sample)", 3))


def held_out_lines(path: Path) -> list[str]:
    """The GRPO run's held-out check (`train.eval_every`), one column per check; nothing when it did not run."""
    if not path.is_file():
        return []
    rows = [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    if not rows:
        return []
    head = "| GRPO held-out check, step | " + " | ".join(str(r["step"]) for r in rows) + " |"
    n = f"the first {int(rows[0]['eval/n'])}" if "eval/n" in rows[0] else "the same"
    lines = ["", f"The GRPO run's held-out check: greedy plans for {n} val samples before its first step and every "
                 "`train.eval_every` steps (`grpo/train/eval.jsonl`).", "", head, "|" + "---|" * (len(rows) + 1)]
    for key, name, digits in HELD_OUT:
        if key in rows[0]:
            lines.append(f"| {name} | " + " | ".join(_f(r.get(key), digits) for r in rows) + " |")
    return lines


# (what, [(coefficient, (model, variant) or "cv"), ...]): each a contrast of predictions on the same val samples
_GAP = {m: [(1.0, (m, "no_image")), (-1.0, (m, "image"))] for m in ("nocot", "grpo")}
DIFFERENCES = (
    ("GRPO minus its fast-and-slow start", [(1.0, ("grpo", "image")), (-1.0, ("cot_mix", "image"))]),
    ("no-CoT SFT: no-image minus image (its grounding gap)", _GAP["nocot"]),
    ("Drive-R1: no-image minus image (its grounding gap)", _GAP["grpo"]),
    ("Drive-R1's grounding gap minus no-CoT's", _GAP["grpo"] + [(-c, k) for c, k in _GAP["nocot"]]),
    ("Drive-R1 minus constant velocity", [(1.0, ("grpo", "image")), (-1.0, "cv")]),
)


def _interval(r: dict | None, digits: int) -> str:
    if r is None or r["value"] is None or r["lo"] is None:
        return "–"
    star = " *" if r["lo"] > 0 or r["hi"] < 0 else ""
    return f"{r['value']:+.{digits}f} ({r['lo']:+.{digits}f} to {r['hi']:+.{digits}f}){star}"


def difference_lines(runs: Path, samples: list) -> list[str]:
    """The table's differences that the issue's claims rest on, each with a 95 % paired-bootstrap interval over the
    val samples (`rewards.compare.contrast`): GRPO against its start, the two grounding gaps and their difference,
    Drive-R1 against constant velocity. A difference whose predictions are missing is left out."""
    cache: dict = {}

    def scores(key):
        if key not in cache:
            if key == "cv":
                cache[key] = sample_scores(samples, {s.id: constant_velocity(s) for s in samples})
            else:
                model, variant = key
                path = runs / "eval" / model / f"predictions_{variant}.jsonl"
                cfg = RewardConfig(require_think=model != "nocot")  # as eval scores it
                cache[key] = sample_scores(samples, read_predictions(path), reward_config=cfg) if path.is_file() \
                    else None
        return cache[key]

    rows = []
    for name, terms in DIFFERENCES:
        files = [(c, scores(k)) for c, k in terms]
        if any(s is None for _, s in files):
            continue
        r = contrast(files)
        rows.append(f"| {name} | {_interval(r['l2_avg'], 2)} | {_interval(r['collision_avg'], 2)} | "
                    f"{_interval(r.get('reward_total'), 3)} |")
    if not rows:
        return []
    return ["", f"Differences on the same {len(samples)} val samples, with 95 % intervals from a paired bootstrap "
                "over them (`drive-r1 score --against`; * the interval excludes 0). They cover the draw of scenes, "
                "not that of the training run.", "",
            "| difference | L2 Avg (m) | Col Avg (%) | reward (T+F+R+M) |", "|---|---|---|---|", *rows]


def results_table(runs: Path, val: Path, limit: int = 0, timings: dict | None = None, train: Path | None = None) -> str:
    samples = read_samples(val)
    if limit:
        samples = samples[:limit]
    cv = score_predictions(samples, {s.id: constant_velocity(s) for s in samples})
    head = ("| method | L2 1s | L2 2s | L2 3s | L2 Avg | Col 1s | Col 2s | Col 3s | Col Avg | L2 Avg no-image "
            "| grounding gap | parse fail | reward | cue named |")
    lines = [f"ST-P3 protocol, {len(samples)} val samples; L2 in m, collision in %.", "", head,
             "|" + "---|" * 14, _row("constant velocity", cv, None)]
    for name, model, variant in ROWS:
        path = runs / "eval" / model / "scores.json"
        if not path.is_file():
            continue
        scores = json.loads(path.read_text())
        other = scores.get("no_image") if variant == "image" else None
        lines.append(_row(name, scores[variant], other))
    lines += difference_lines(runs, samples)
    lines += fact_lines(runs)
    if train is not None and train.is_file():
        lines += fit_table(read_samples(train), samples)
    lines += held_out_lines(runs / "grpo" / "train" / "eval.jsonl")
    qa = runs / "eval" / "stage1_qa.json"
    if qa.is_file():
        q = json.loads(qa.read_text())
        lines += ["", f"Stage-1 model, val domain QA ({q['n_pairs']} pairs): exact answers "
                      f"{100 * q['accuracy_image']:.1f}% with the images, {100 * q['accuracy_blank']:.1f}% with blank "
                      f"images; answer NLL {q['nll_image']:.3f} vs {q['nll_blank']:.3f} nats/token.", "",
                  "| QA domain | exact, images | exact, blank | always the most common answer |", "|---|---|---|---|"]
        lines += [f"| {d} | {100 * r['image']:.1f}% | {100 * r['blank']:.1f}% | "
                  f"{_pct(r.get('always_mode'))} |" for d, r in q["by_domain"].items()]
        asked = sorted((k, r) for k, r in q["by_question"].items() if r["n"] >= 10 and "recall_image" in r)
        if asked:  # free-text sets (DriveLM) ask most questions once
            lines += ["", "| question | n | exact, images | always the most common answer | mean recall over its "
                          "answers, images |", "|---|---|---|---|---|"]
            lines += [f"| {k} | {r['n']} | {100 * r['image']:.1f}% | {100 * r['always_mode']:.1f}% | "
                      f"{100 * r['recall_image']:.1f}% |" for k, r in asked[:40]]
    if timings:
        lines += ["", "| step | wall time (s) |", "|---|---|"] + [f"| {k} | {v:.0f} |" for k, v in timings.items()]
    return "\n".join(lines)
