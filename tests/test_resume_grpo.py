"""Resume exactness on CPU: 6 straight steps == 3 steps (+ a 4th, logged but not saved), a hard process death in step 5, resume, 3 more steps
(identical final weights, identical logged metrics). An interrupted checkpoint write is never picked up.

This file is also the training script the test runs: `python test_resume_grpo.py RUN_DIR [--die-in-step N]`.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from grpo_core import checkpoint as ckpt
from grpo_core.dist import DistEnv

HERE = Path(__file__).resolve().parent


def _script(run_dir: str, die_in_step: int | None) -> None:
    torch.set_num_threads(1)
    from test_grpo_micro_vlm import build_micro, make_prompts, micro_cfg, reward_fn

    from grpo_core.grpo import grpo_train

    calls = {"n": 0}

    def dying_reward(prompts, comp, g):
        calls["n"] += 1  # one call per step (a resumed run counts from its first new step)
        if die_in_step is not None and calls["n"] == die_in_step:
            os._exit(137)  # no cleanup, no atexit: the process just ends, as under SIGKILL
        return reward_fn(prompts, comp, g)

    # an always-sampling policy (the rank's generator, not ReplayPolicy's per-prompt one) exercises RNG resume
    policy = build_micro(seed=3)
    cfg = micro_cfg(steps=6, prompts_per_step=2, save_every=3, keep_last=2, out_dir=run_dir, mu=2, lr=3e-3)
    grpo_train(policy, make_prompts(5, seed=4), dying_reward, cfg, env=DistEnv())


def _run(run_dir: Path, die_in_step: int | None = None) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1",
           "PYTHONPATH": os.pathsep.join([str(HERE.parent), str(HERE), os.environ.get("PYTHONPATH", "")])}
    cmd = [sys.executable, str(HERE / "test_resume_grpo.py"), str(run_dir)]
    if die_in_step is not None:
        cmd += ["--die-in-step", str(die_in_step)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=150)


def _metrics(run_dir: Path) -> list[dict]:
    rows = [json.loads(ln) for ln in (run_dir / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in r.items() if not k.startswith("perf/")} for r in rows]


def test_resume_after_hard_kill_is_bit_identical(tmp_path):
    straight, broken = tmp_path / "straight", tmp_path / "broken"
    p = _run(straight)
    assert p.returncode == 0, p.stderr[-3000:]
    p = _run(broken, die_in_step=5)  # step 4 is logged, not saved: the resumed log must drop it
    assert p.returncode == 137, p.stderr[-3000:]
    assert [s for s, _ in ckpt.list_checkpoints(broken)] == [3]
    p = _run(broken)  # same command: it finds step 3 and goes on
    assert p.returncode == 0, p.stderr[-3000:]
    assert "resumed from" in p.stdout

    assert [s for s, _ in ckpt.list_checkpoints(straight)] == [3, 6]
    a = load_file(str(straight / "checkpoints/step-00000006/model.safetensors"))
    b = load_file(str(broken / "checkpoints/step-00000006/model.safetensors"))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    for name in ("optimizer.safetensors", "ref_model.safetensors"):
        oa = load_file(str(straight / "checkpoints/step-00000006" / name))
        ob = load_file(str(broken / "checkpoints/step-00000006" / name))
        assert all(torch.equal(oa[k], ob[k]) for k in oa), name
    ma, mb = _metrics(straight), _metrics(broken)
    assert [r["step"] for r in mb] == [1, 2, 3, 4, 5, 6]
    assert ma == mb  # losses, rewards, KL, grad norms, lr: all bit-identical
    assert len({r["train/loss"] for r in ma}) > 1  # the runs actually trained


def test_interrupted_checkpoint_write_is_never_picked_up(tmp_path, monkeypatch):
    from grpo_core.toy import ToyPolicy

    model = ToyPolicy()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    env = DistEnv()
    ckpt.save_checkpoint(env, tmp_path, 1, model, opt, sched, {"data_cursor": 1})

    def crash(*a, **k):
        raise OSError("disk full (simulated)")

    monkeypatch.setattr(ckpt, "save_file", crash)  # dies after the temp dir exists, before state.json
    with pytest.raises(OSError, match="simulated"):
        ckpt.save_checkpoint(env, tmp_path, 2, model, opt, sched, {"data_cursor": 2})
    assert (tmp_path / "checkpoints/.tmp-step-00000002").is_dir()
    assert ckpt.latest_checkpoint(tmp_path).name == "step-00000001"
    # a directory with the final name but no state.json (torn copy) is not complete either
    (tmp_path / "checkpoints/step-00000005").mkdir()
    assert ckpt.latest_checkpoint(tmp_path).name == "step-00000001"
    monkeypatch.undo()
    ckpt.save_checkpoint(env, tmp_path, 3, model, opt, sched, {"data_cursor": 3})
    assert not list((tmp_path / "checkpoints").glob(".tmp-*"))  # the next save cleans up the leftover
    assert ckpt.latest_checkpoint(tmp_path).name == "step-00000003"


def test_load_refuses_other_world_size(tmp_path):
    from grpo_core.toy import ToyPolicy

    model = ToyPolicy()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    path = ckpt.save_checkpoint(DistEnv(), tmp_path, 1, model, opt, sched, {})
    with pytest.raises(ValueError, match="world_size 1"):
        ckpt.load_checkpoint(DistEnv(world_size=2), path, model, opt, sched)


def test_rng_state_round_trip_restores_torch_numpy_python():
    import random

    import numpy as np

    tensors, scalars = ckpt.rng_state()
    tensors, scalars = dict(tensors), json.loads(json.dumps(scalars))  # what a JSON file gives back
    first = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    ckpt.set_rng_state(tensors, scalars)
    again = (torch.rand(3), np.random.rand(3), [random.random() for _ in range(3)])
    assert torch.equal(first[0], again[0]) and np.array_equal(first[1], again[1]) and first[2] == again[2]


if __name__ == "__main__":
    args = sys.argv[1:]
    die = int(args[args.index("--die-in-step") + 1]) if "--die-in-step" in args else None
    _script(args[0], die)


def test_a_resumed_run_names_the_keys_its_config_changed_even_ones_the_checkpoint_lacks():
    from grpo_core.config import GRPOConfig
    from grpo_core.train_common import config_changes, to_dict

    saved = to_dict(GRPOConfig())
    assert config_changes(saved, GRPOConfig(steps=50, progress=False)) == []  # free to change on resume
    assert config_changes(saved, GRPOConfig(lr=3e-6, beta=0.1)) == ["beta", "lr"]
    older = {k: v for k, v in saved.items() if k != "greedy_rollout"}  # a run from before the key existed
    assert config_changes(older, GRPOConfig()) == []  # it ran with the default
    assert config_changes(older, GRPOConfig(greedy_rollout=True)) == ["greedy_rollout"]
