"""`drive-r1 viz`: pictures of predictions and of training curves.

Each sample picture shows the first camera image beside a bird's-eye plot (history, GT future, prediction, agent
boxes now and along their futures) and the model's reasoning text. With `--metrics RUN/metrics.jsonl` it also
plots the reward and KL curves of a GRPO run, and its held-out check when the run wrote `RUN/eval.jsonl`.
matplotlib comes from the `plot` extra.
"""

from __future__ import annotations

import argparse
import math
import os
import textwrap
from pathlib import Path

from data.schema import iter_jsonl, read_samples
from rewards.cli import check_ids, match_predictions, read_predictions


def _plt():
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise ValueError("drive-r1 viz needs matplotlib: pip install 'drive-r1[plot]'") from None
    return plt


def _box(x: float, y: float, yaw: float, length: float, width: float) -> tuple[list[float], list[float]]:
    c, s = math.cos(yaw), math.sin(yaw)
    corners = [(length / 2, width / 2), (length / 2, -width / 2), (-length / 2, -width / 2), (-length / 2, width / 2)]
    xs = [x + c * a - s * b for a, b in corners]
    ys = [y + s * a + c * b for a, b in corners]
    return xs + xs[:1], ys + ys[:1]


def draw_sample(sample, pred: str | list | None, path: Path) -> None:
    from PIL import Image

    from rewards.parse import parse_output

    plt = _plt()
    fig, (ax_img, ax_bev, ax_txt) = plt.subplots(1, 3, figsize=(13, 4.6), gridspec_kw={"width_ratios": [1, 1, 1.2]})
    paths = sample.image_paths()
    if paths and paths[0].is_file():
        ax_img.imshow(Image.open(paths[0]).convert("RGB"))
        ax_img.set_title(sample.images[0]["camera"])
    ax_img.axis("off")

    # Bird's-eye view: plot x forward as up, y left as left, i.e. plot (-y, x).
    for a in sample.agents:
        colour = "tab:orange" if a.category == "pedestrian" else "tab:blue"
        bx, by = _box(*a.pose, *a.size)
        ax_bev.fill([-v for v in by], bx, color=colour, alpha=0.5)
        fut = [p for p in a.future if p is not None]
        if fut:
            ax_bev.plot([-p[1] for p in fut], [p[0] for p in fut], ":", color=colour, lw=1)
    hist = sample.ego_history + [[0.0, 0.0]]
    ax_bev.plot([-p[1] for p in hist], [p[0] for p in hist], "k.-", label="history")
    ax_bev.plot([0] + [-p[1] for p in sample.future], [0] + [p[0] for p in sample.future], "g.-", label="GT")
    text, points = "(no prediction)", None
    if isinstance(pred, str):  # a model's raw output
        parsed = parse_output(pred)
        text, points = pred, None if parsed.points is None else parsed.points.tolist()
    elif pred is not None:  # a trajectory
        points = pred
    if points is not None:
        ax_bev.plot([0] + [-p[1] for p in points], [0] + [p[0] for p in points], "r.-", label="prediction")
    ex, ey = _box(0.5, 0.0, 0.0, 4.084, 1.85)
    ax_bev.fill([-v for v in ey], ex, color="k", alpha=0.3)
    ax_bev.set_xlim(-25, 25)
    ax_bev.set_ylim(-12, 45)
    ax_bev.set_aspect("equal")
    ax_bev.legend(loc="lower right", fontsize=7)
    ax_bev.set_title(f"{sample.id}  command {sample.command}")
    ax_txt.axis("off")
    wrapped = "\n".join(textwrap.fill(p, 60) for p in text.split("\n"))
    gt = f"GT meta-action: {sample.meta_action['lateral']}, {sample.meta_action['longitudinal']}"
    ax_txt.text(0, 1, gt + "\n\n" + wrapped, va="top", fontsize=7, family="monospace", transform=ax_txt.transAxes)
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)


def _rows(path: str | Path) -> list[dict]:
    """The JSON objects with a 'step' key of a metrics JSONL. A bad line, a 'step' that is not a whole number or a
    value that is not a number (null is allowed: nothing drawn there) raises naming FILE:LINE and the key."""
    rows = []
    for where, r in iter_jsonl(path):
        if not (isinstance(r, dict) and "step" in r):
            continue
        if not (isinstance(r["step"], int) and not isinstance(r["step"], bool)):
            raise ValueError(f"{where}: 'step' is {r['step']!r}, not a whole number")
        for k, v in r.items():
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float))):
                raise ValueError(f"{where}: {k!r} is {v!r}, not a number")
        rows.append(r)
    if not rows:
        raise ValueError(f"{path}: no metric rows with a 'step' key")
    return rows


Curves = tuple[list[dict], list[dict], Path]  # (metrics rows, eval rows, the eval.jsonl path)


def read_curves(metrics_path: str | Path) -> Curves:
    """The rows `plot_curves` draws: the metrics JSONL's and those of the `eval.jsonl` beside it, if any."""
    rows = _rows(metrics_path)
    eval_path = Path(metrics_path).with_name("eval.jsonl")
    return rows, _rows(eval_path) if eval_path.is_file() else [], eval_path


EVAL_REWARDS = ("eval/reward_total", "eval/paper_reward_total", "eval/sampled_reward_total")


def plot_curves(metrics_path: str | Path, path: Path, curves: Curves | None = None) -> list[str]:
    """Reward (total and per component) and KL against step from a GRPO metrics JSONL, and the held-out check
    (reward and L2 Avg) from the `eval.jsonl` beside it when there is one. Returns the keys drawn. `curves`:
    what `read_curves(metrics_path)` returned, when the caller has read them already."""
    plt = _plt()
    rows, evals, eval_path = curves if curves is not None else read_curves(metrics_path)
    reward_keys = sorted(k for k in rows[0] if k.startswith("reward/") and k.endswith("mean"))
    kl_keys = [k for k in rows[0] if k.split("/")[-1] in ("kl", "kl_mean")]
    fig, axes = plt.subplots(1, 3 if evals else 2, figsize=(16 if evals else 11, 4))
    ax_r, ax_k = axes[0], axes[1]
    steps = [r["step"] for r in rows]
    for k in reward_keys:
        ax_r.plot(steps, [r.get(k, float("nan")) for r in rows], label=k, lw=2 if "total" in k else 1)
    ax_r.set_xlabel("step")
    ax_r.set_title("reward (each step's own training prompts)")
    ax_r.legend(fontsize=7)
    for k in kl_keys:
        ax_k.plot(steps, [r.get(k, float("nan")) for r in rows], label=k)
    ax_k.set_xlabel("step")
    ax_k.set_title("KL to reference (k3)")
    drawn = reward_keys + kl_keys
    if evals:
        ax_e = axes[2]
        e_steps = [r["step"] for r in evals]
        for k in (k for k in EVAL_REWARDS if k in evals[0]):
            ax_e.plot(e_steps, [r.get(k, float("nan")) for r in evals], "o-", label=k)
            drawn.append(k)
        ax_e.set_xlabel("step")
        ax_e.set_ylabel("reward")
        ax_e.set_title(f"held-out check ({eval_path.name})")
        if "eval/l2_avg" in evals[0]:
            ax_l = ax_e.twinx()
            ax_l.plot(e_steps, [r.get("eval/l2_avg", float("nan")) for r in evals], "s--", color="grey",
                      label="eval/l2_avg (m, right)")
            ax_l.set_ylabel("L2 Avg (m)")
            ax_l.legend(fontsize=7, loc="center right")
            drawn.append("eval/l2_avg")
        ax_e.legend(fontsize=7, loc="center left")
    fig.tight_layout()
    _save(fig, path)
    plt.close(fig)
    return drawn


def _save(fig, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=90)
    os.replace(tmp, path)


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 viz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="planning samples JSONL (the val set)")
    ap.add_argument("--predictions", help="predictions JSONL ({id, text} or {id, trajectory} lines)")
    ap.add_argument("--metrics", help="a GRPO run's metrics.jsonl: also plot reward and KL curves, and the held-out "
                    "check from the eval.jsonl beside it")
    ap.add_argument("--out", required=True, help="output directory for the PNGs")
    ap.add_argument("--n", type=int, default=4, help="number of samples to draw (default 4; 0 = none)")
    args = ap.parse_args(argv)
    if args.n < 0:
        raise ValueError(f"--n must be >= 0 (got {args.n})")
    out = Path(args.out)
    samples = read_samples(args.data, check_images=True)  # an empty file is refused, so is empty PRED
    preds = dict(read_predictions(args.predictions)) if args.predictions else {}
    if args.predictions:  # `score`'s rule: every prediction id names a sample of --data
        check_ids(match_predictions(samples, preds)[1], len(preds), args.predictions, args.data)
    curves = read_curves(args.metrics) if args.metrics else None  # every input read before any picture is written
    for s in samples[: args.n]:
        draw_sample(s, preds.get(s.id), out / f"sample_{s.id}.png")
    print(f"wrote {min(args.n, len(samples))} sample pictures to {out}")
    if args.metrics:
        keys = plot_curves(args.metrics, out / "grpo_curves.png", curves)
        print(f"wrote {out / 'grpo_curves.png'} ({', '.join(keys)})")
    return 0
