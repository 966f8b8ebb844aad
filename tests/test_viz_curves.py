"""`drive-r1 viz --metrics`: the training curves, and the held-out panel when the run wrote an eval.jsonl."""

import json

import pytest

from drive_r1.viz import plot_curves


def _write(path, rows):
    path.write_text("".join(json.dumps(r) + "\n" for r in rows))


def test_curves_draw_the_held_out_check_when_the_run_has_one(tmp_path):
    train = [{"step": s, "reward/total_mean": 1.0 + s / 10, "reward/format_mean": 1.0, "train/kl": s / 1000}
             for s in range(1, 5)]
    _write(tmp_path / "metrics.jsonl", train)
    keys = plot_curves(tmp_path / "metrics.jsonl", tmp_path / "a.png")
    assert keys == ["reward/format_mean", "reward/total_mean", "train/kl"]
    assert (tmp_path / "a.png").stat().st_size > 1000
    _write(tmp_path / "eval.jsonl", [{"step": s, "eval/reward_total": 2.0, "eval/paper_reward_total": 1.9,
                                      "eval/l2_avg": 1.1 - s / 100, "perf/eval_s": 1.0} for s in (0, 2, 4)])
    keys = plot_curves(tmp_path / "metrics.jsonl", tmp_path / "b.png")
    assert keys[3:] == ["eval/reward_total", "eval/paper_reward_total", "eval/l2_avg"]
    assert (tmp_path / "b.png").stat().st_size > (tmp_path / "a.png").stat().st_size  # a third panel
    (tmp_path / "eval.jsonl").write_text("\n")
    with pytest.raises(ValueError, match="eval.jsonl: no metric rows"):
        plot_curves(tmp_path / "metrics.jsonl", tmp_path / "c.png")
