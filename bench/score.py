"""Time `drive-r1 score` on a nuScenes-val-sized synthetic set: 6,019 samples x 20 agents, CoT text predictions.

    python -m bench.score [--samples 6019] [--agents 20] [--repeats 3]

Prints the median wall time of `score_predictions` (parse + 4 rewards + L2 + grid collision) per collision mode,
and of the whole CLI (JSONL read and validation included). The samples are random but driving-like: agents in
lanes around a forward-moving ego, so the collision test does real work.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from data.schema import Agent, PlanningSample, read_samples, write_jsonl
from data.text import format_decision, format_trajectory
from rewards.cli import main as score_main
from rewards.cli import score_predictions

CATEGORIES = ("car", "car", "car", "truck", "bus", "pedestrian", "bicycle", "traffic_cone")


def synthetic(n: int, n_agents: int, seed: int = 0) -> tuple[list[PlanningSample], dict[str, str]]:
    rng = np.random.default_rng(seed)
    samples, preds = [], {}
    for i in range(n):
        v = rng.uniform(0, 12)
        fut = np.cumsum(np.stack([np.full(6, v * 0.5), rng.normal(0, 0.1, 6)], -1), 0)
        agents = []
        for k in range(n_agents):
            x0, y0 = rng.uniform(-40, 40), rng.choice([-7.0, -3.5, 0.0, 3.5, 7.0]) + rng.normal(0, 0.3)
            va, yaw = rng.uniform(0, 12), rng.normal(0, 0.05) + (np.pi if rng.random() < 0.3 else 0.0)
            steps = [[x0 + va * 0.5 * (t + 1) * np.cos(yaw), y0 + va * 0.5 * (t + 1) * np.sin(yaw), yaw]
                     if rng.random() > 0.05 else None for t in range(6)]
            agents.append(Agent(id=f"{i}-{k}", category=str(rng.choice(CATEGORIES)), size=[4.5, 1.9],
                                pose=[x0, y0, yaw], future=steps))
        meta = {"lateral": "straight", "longitudinal": "keep speed"}
        samples.append(PlanningSample(
            id=f"s{i:05d}", scene=f"scene-{i // 40:04d}", images=[], ego_history=[[-2.0 * v, 0.0]] * 4,
            ego_status={"speed": v, "accel": 0.0, "yaw_rate": 0.0}, command="FORWARD", future=fut.tolist(),
            future_mask=[1] * 6, meta_action=meta, agents=agents,
        ))
        pred = fut + rng.normal(0, 0.3, fut.shape) * np.arange(1, 7)[:, None] / 3
        think = "Road ahead: two lanes. A car ahead keeps its lane. " + format_decision(meta)
        preds[samples[-1].id] = f"<think>{think}</think>\n{format_trajectory(pred)}<|im_end|>"
    return samples, preds


def timed(fn, repeats: int) -> tuple[list[float], list[float]]:
    """-> (wall seconds, process CPU seconds) per run. On a shared box the CPU time is the steadier number."""
    wall, cpu = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return wall, cpu


def _summary(wall: list[float], cpu: list[float]) -> str:
    return (f"median {statistics.median(wall):.2f} s wall, {statistics.median(cpu):.2f} s cpu "
            f"(wall runs {', '.join(f'{t:.2f}' for t in wall)})")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--samples", type=int, default=6019)
    ap.add_argument("--agents", type=int, default=20)
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    samples, preds = synthetic(args.samples, args.agents)
    print(f"{args.samples} samples x {args.agents} agents; {platform.processor() or platform.machine()}, "
          f"{os.cpu_count()} cpus, python {platform.python_version()}")
    for mode in ("grid", "polygon"):
        res = {}
        wall, cpu = timed(lambda: res.update(score_predictions(samples, preds, "stp3", mode)), args.repeats)  # noqa: B023
        print(f"score_predictions stp3/{mode}: {_summary(wall, cpu)}; L2 avg {res['l2']['avg']:.3f} m, "
              f"collision avg {res['collision']['avg']:.3f} %")
    with tempfile.TemporaryDirectory() as d:
        val, pred = Path(d) / "val.jsonl", Path(d) / "pred.jsonl"
        write_jsonl(val, samples)
        write_jsonl(pred, [{"id": k, "text": v} for k, v in preds.items()])
        argv = ["--data", str(val), "--predictions", str(pred), "--json"]
        with open(os.devnull, "w") as devnull, contextlib.redirect_stdout(devnull), contextlib.redirect_stderr(devnull):
            wall, cpu = timed(lambda: score_main(argv), args.repeats)
        print(f"drive-r1 score (read + validate + score, grid): {_summary(wall, cpu)}")
        wall, cpu = timed(lambda: read_samples(val), args.repeats)
        print(f"  of which data.schema.read_samples: {_summary(wall, cpu)}")


if __name__ == "__main__":
    main()
