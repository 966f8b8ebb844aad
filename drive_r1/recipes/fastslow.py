"""`drive-r1 data fast-slow --model NOCOT_DIR --data TRAIN.jsonl --out STAGE2.jsonl [--quantile Q]`.

The paper's fast-and-slow split. A model trained to output the trajectory directly (no CoT) plans every training
scene; its per-scene error is the scene's difficulty. Scenes above the Q-quantile of that error (the hard ones)
get `cot_mode = "long"`, the rest `"short"`. A prediction that fails to parse counts as infinitely hard. The
stage-2 SFT (`target = "mix"`) trains on this file. Image paths are rewritten relative to the output file, so it
can live in a run directory away from the dataset. A sidecar `STAGE2.difficulty.json` keeps every scene's error.
A CoT model (its run's config.toml says so, or most of its answers open a `<think>` block and do not parse) is
refused before anything is written: its errors would not measure difficulty.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Sequence

import numpy as np

from data.args import non_negative_int, positive_int
from data.schema import PlanningSample, relocate, same_file, write_jsonl
from data.text import THINK_OPEN
from drive_r1.recipes.common import (
    check_out_file,
    model_and_samples,
    write_json,
)
from drive_r1.recipes.evaluate import generate_predictions, run_cot_setting
from grpo_core.dist import barrier, init_distributed, shutdown
from rewards import parse_many, points_array
from rewards.metrics import gt_arrays
from rewards.rewards import trajectory_distance
from vlm import load_pretrained


def scene_errors(samples: Sequence[PlanningSample], texts: Sequence[str]) -> np.ndarray:
    """[N] mean per-waypoint L2 (m) over valid steps; inf where the output does not parse."""
    pred, ok = points_array(parse_many(texts))
    gt, mask = gt_arrays(samples)
    d = trajectory_distance(pred, gt, mask.astype(np.float64), "mean")
    return np.where(ok, d, np.inf)


def quantile_arg(text: str) -> float:
    """argparse type of --quantile: a finite number in [0, 1]."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
    if not (math.isfinite(value) and 0.0 <= value <= 1.0):
        raise argparse.ArgumentTypeError(f"must be a number in [0, 1], got {text}")
    return value


def sidecar(out: Path) -> Path:
    """The difficulty sidecar written beside the output JSONL."""
    return out.with_suffix(".difficulty.json")


def check_outputs(data: Path, out: Path) -> None:
    """Neither output (--out, its difficulty sidecar) may be the --data file, and both must be writable."""
    for path in (out, sidecar(out)):
        if same_file(path, data):
            what = "is" if path == out else f"would write its sidecar {path}, which is"
            raise ValueError(f"--out {out}: {what} the --data file (the input is never overwritten)")
        check_out_file(path)


def check_no_cot_run(model_dir: str) -> None:
    """Refuse a model whose run's config.toml says it was trained with CoT targets."""
    if run_cot_setting(model_dir):
        raise ValueError(f"--model {model_dir}: a CoT model (its run's config.toml trains with CoT); fast-slow needs "
                         "the no-CoT model (target = \"none\")")


def check_answers(model_dir: str, texts: Sequence[str], errors: np.ndarray, warn: bool = True) -> None:
    """Refuse when most answers fail to parse because the model writes CoT: a CoT model, prompted without CoT,
    reasons until it runs out of tokens, and every scene would count as hard. Unparsed answers without a CoT (an
    undertrained no-CoT model) are kept as hard scenes, with a warning when they are most of them."""
    failed = [t for t, e in zip(texts, errors) if not np.isfinite(e)]
    if 2 * len(failed) <= len(texts):
        return
    if 2 * sum(THINK_OPEN in t for t in failed) > len(texts):
        raise ValueError(f"--model {model_dir}: {len(failed)} of {len(texts)} answers do not parse, most of them a "
                         f"{THINK_OPEN} CoT; fast-slow needs the no-CoT model (target = \"none\"), not a CoT one")
    if warn:
        print(f"drive-r1: warning: {len(failed)} of {len(texts)} answers of --model {model_dir} do not parse; each "
              "counts as a hard scene", file=sys.stderr)


def assign_modes(errors: np.ndarray, quantile: float) -> tuple[list[str], float]:
    """'long' where the error is above the `quantile` of the finite errors, else 'short'. Returns the threshold."""
    if not 0.0 <= quantile <= 1.0:
        raise ValueError(f"--quantile must be in [0, 1], got {quantile}")
    finite = errors[np.isfinite(errors)]
    threshold = float(np.quantile(finite, quantile)) if finite.size else 0.0
    return ["long" if e > threshold else "short" for e in errors], threshold


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 data fast-slow", description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="the no-CoT SFT checkpoint directory")
    ap.add_argument("--data", required=True, help="training samples JSONL")
    ap.add_argument("--out", required=True, help="output JSONL with cot_mode set per sample")
    ap.add_argument("--quantile", type=quantile_arg, default=0.5,
                    help="scenes whose no-CoT error is above this quantile get long CoT (default 0.5)")
    ap.add_argument("--batch-size", type=positive_int, default=48,
                    help="prompts per generation batch, >= 1 (default 48)")
    ap.add_argument("--limit", type=non_negative_int, default=0,
                    help="use only the first N training samples (0 = all)")
    ap.add_argument("--bf16", action="store_true", help="generate under bfloat16 autocast")
    args = ap.parse_args(argv)
    out = Path(args.out)
    check_outputs(Path(args.data), out)
    samples = model_and_samples(args.model, args.data, args.limit)  # an empty file is refused there
    check_no_cot_run(args.model)
    env = init_distributed("auto")
    model, tok = load_pretrained(args.model, device=env.device)
    preds = generate_predictions(model, tok, samples, cot=False, batch_size=args.batch_size, max_new_tokens=96,
                                 env=env, desc="difficulty", bf16=args.bf16)
    texts = [p["text"] for p in preds]
    errors = scene_errors(samples, texts)
    check_answers(args.model, texts, errors, warn=env.is_main)
    modes, threshold = assign_modes(errors, args.quantile)
    if env.is_main:
        out.parent.mkdir(parents=True, exist_ok=True)
        staged = [relocate(s, out.parent) for s in samples]
        for s, m in zip(staged, modes):
            s.cot_mode = m
        write_jsonl(out, staged)
        n_long = modes.count("long")
        write_json(sidecar(out), {
            "quantile": args.quantile, "threshold_m": threshold, "n": len(samples), "long": n_long,
            "short": len(samples) - n_long, "parse_failures": int(np.isinf(errors).sum()),
            "errors": {s.id: (None if not np.isfinite(e) else round(float(e), 4)) for s, e in zip(samples, errors)},
        })
        print(f"fast-slow: {n_long} long / {len(samples) - n_long} short CoT (threshold {threshold:.3f} m at "
              f"quantile {args.quantile}); wrote {out}")
    barrier(env, "fast-slow end")  # no rank tears the process group down while rank 0 still writes (as eval does)
    shutdown()
    return 0
