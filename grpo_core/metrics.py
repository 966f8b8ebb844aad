"""Metrics: exact cross-rank reduction from sums, flat `group/name` keys, a JSONL file and a tqdm bar on rank 0.

Each rank accumulates *sums* (value sum, square sum, count) and one collective adds them up, so a mean or std over
the global batch is exact, not a mean of per-rank means.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from grpo_core.dist import DistEnv, reduce_sums


class Sums:
    """Named running sums for exact means and stds over ranks."""

    def __init__(self) -> None:
        self.s: dict[str, float] = {}

    def add(self, name: str, value: float) -> None:
        self.s[name] = self.s.get(name, 0.0) + float(value)

    def add_values(self, name: str, values: torch.Tensor) -> None:
        """Add sum, square sum and count of `values` (any shape) under name.sum / name.sq / name.n."""
        v = values.detach().double().reshape(-1).cpu()
        self.add(f"{name}.sum", v.sum().item())
        self.add(f"{name}.sq", (v * v).sum().item())
        self.add(f"{name}.n", v.numel())

    def reduce(self, env: DistEnv) -> dict[str, float]:
        return reduce_sums(env, self.s)


def mean_std(reduced: dict[str, float], name: str) -> tuple[float, float]:
    """Mean and Bessel std of the values added with `add_values(name, ...)` on all ranks."""
    n, s, sq = reduced[f"{name}.n"], reduced[f"{name}.sum"], reduced[f"{name}.sq"]
    if n == 0:
        return float("nan"), float("nan")
    mean = s / n
    var = (sq - n * mean * mean) / (n - 1) if n > 1 else 0.0
    return mean, math.sqrt(max(var, 0.0))


def ratio(reduced: dict[str, float], num: str, den: str) -> float:
    d = reduced.get(den, 0.0)
    return reduced.get(num, 0.0) / d if d else 0.0


class MetricsLogger:
    """Appends one JSON object per step to `RUN/metrics.jsonl` (or `RUN/<name>`) on rank 0; shows a tqdm bar there.

    On resume, `truncate_after(step)` drops lines past the checkpoint's step (a run killed after logging but
    before saving), so the file reads as if the run had never stopped.
    """

    BAR_KEYS = ("reward/total_mean", "train/loss", "train/kl", "completion/length_mean")

    def __init__(self, env: DistEnv, run_dir: str, total_steps: int, start_step: int = 0, progress: bool = True,
                 name: str = "metrics.jsonl"):
        self.active = env.is_main
        self.path = Path(run_dir) / name if (run_dir and self.active) else None
        self.bar = None
        if self.active and progress:
            from tqdm import tqdm

            self.bar = tqdm(total=total_steps, initial=start_step, dynamic_ncols=True, desc="train")

    def truncate_after(self, step: int) -> None:
        if self.path is None or not self.path.is_file():
            return
        kept = [ln for ln in _records(self.path) if json.loads(ln)["step"] <= step]  # a cut-short last line goes
        tmp = self.path.with_name(self.path.name + ".tmp")
        tmp.write_text("".join(ln + "\n" for ln in kept))
        os.replace(tmp, self.path)

    def log(self, step: int, metrics: dict[str, Any]) -> None:
        if not self.active:
            return
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with open(self.path, "a") as f:
                f.write(json.dumps({"step": step, **metrics}, sort_keys=True) + "\n")
        if self.bar is not None:
            self.bar.update(1)
            self.bar.set_postfix({k.split("/")[-1]: f"{metrics[k]:.4g}" for k in self.BAR_KEYS if k in metrics})

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _records(path: Path) -> list[str]:
    """The non-blank lines of a metrics file being resumed, each a JSON object with a "step". A last line cut
    short, which a run killed while writing leaves, is dropped; a bad line before it is a ValueError naming it."""
    lines = [(i, ln) for i, ln in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines(), 1)
             if ln.strip()]
    kept = []
    for n, (i, ln) in enumerate(lines):
        try:
            rec = json.loads(ln)
        except json.JSONDecodeError:
            rec = None
        if isinstance(rec, dict) and isinstance(rec.get("step"), int):
            kept.append(ln)
        elif n < len(lines) - 1:
            raise ValueError(f"{path}:{i}: not a metrics record (a JSON object with an integer 'step')")
    return kept
