"""A 2-process GRPO step (torchrun, gloo, CPU) on the micro VLM equals a 1-process step over the union of both
ranks' prompts, for `grpo` and `dapo` (and 2 SFT steps on the toy model likewise); and a rank that dies makes the other fail fast with a clear message.

The model runs in float64. In float32 the loss and the grad norm still agree to ~1e-7, but AdamW's first update
(about lr * sign(g)) amplifies round-off in near-zero gradient entries to ~1e-5 in a few weights at lr 1e-3, which
says nothing about the data-parallel math this test is for.

This file is also the torchrun worker: `python -m torch.distributed.run --nproc_per_node 2 test_dist_grpo.py MODE OUT`.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

HERE = Path(__file__).resolve().parent
LOSS_TYPES = ("grpo", "dapo")


def _train_once(loss_type: str, env):
    from test_grpo_micro_vlm import ReplayPolicy, build_micro, make_prompts, micro_cfg, reward_fn

    from grpo_core.grpo import grpo_train

    policy = ReplayPolicy(build_micro(seed=1).double())
    # micro_batch_size 4 over 6 rows per rank and over 12 rows alone: accumulation differs between the runs too
    hist = grpo_train(policy, make_prompts(4, seed=2, dtype=torch.float64), reward_fn, micro_cfg(loss_type=loss_type),
                      env=env)
    return policy, hist


def _sft_once(env):
    from test_sft import copy_examples

    from grpo_core.config import SFTConfig
    from grpo_core.sft import sft_train
    from grpo_core.toy import ToyPolicy

    torch.manual_seed(0)
    policy = ToyPolicy().double()
    cfg = SFTConfig(steps=2, batch_size=8, micro_batch_size=3, lr=3e-3, progress=False, device="cpu")
    return policy, sft_train(policy, copy_examples(), cfg, env=env)


def _worker(mode: str, out: str) -> None:
    torch.set_num_threads(1)  # two processes on two cores
    from grpo_core.dist import all_reduce_sum, init_distributed

    env = init_distributed("cpu", timeout_s=float(os.environ.get("TEST_PG_TIMEOUT", "60")))
    if mode in ("dead", "stuck"):
        # Both ranks first finish one collective, so the group is connected before rank 1 goes: a rank that dies
        # while gloo is still connecting fails rank 0 in init_distributed instead (a clear message too, but not
        # the one this test is about; it happened on a loaded machine).
        all_reduce_sum(env, torch.ones(1), name="hello")
        if env.rank == 1:
            if mode == "stuck":
                time.sleep(60)  # alive but never joins: only the process-group timeout can end the wait
            os._exit(0)  # this rank is gone without a word
        time.sleep(0.5)
        all_reduce_sum(env, torch.ones(3), name="probe")
        return
    for lt in LOSS_TYPES:
        policy, hist = _train_once(lt, env)
        tensors = {k: v.clone().contiguous() for k, v in policy.state_dict().items()}  # clones: tied weights
        tensors["loss"] = torch.tensor([hist[0]["train/loss"]], dtype=torch.float64)
        tensors["grad_norm"] = torch.tensor([hist[0]["train/grad_norm"]], dtype=torch.float64)
        save_file(tensors, os.path.join(out, f"{lt}_rank{env.rank}.safetensors"))
    policy, hist = _sft_once(env)
    tensors = {k: v.clone().contiguous() for k, v in policy.state_dict().items()}
    tensors["loss"] = torch.tensor([hist[-1]["train/loss"]], dtype=torch.float64)
    save_file(tensors, os.path.join(out, f"sft_rank{env.rank}.safetensors"))


def _torchrun(mode: str, out: Path, timeout: float, extra_env: dict | None = None):
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(extra_env or {})}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), str(HERE), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(HERE / "test_dist_grpo.py"), mode, str(out)]
    return subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=timeout)


def test_two_process_step_equals_single_process_over_union(tmp_path):
    t0 = time.time()
    proc = _torchrun("train", tmp_path, timeout=110)
    if proc.returncode != 0:
        # torchrun returned non-zero once in about 40 runs on the 2-core box and the rerun passed (the cause was not
        # captured). A wrong result is deterministic and fails the second launch too; both stderr tails are kept.
        first = proc.stderr[-3000:]
        t0 = time.time()
        proc = _torchrun("train", tmp_path, timeout=110)
        assert proc.returncode == 0, "first launch:\n" + first + "\nsecond launch:\n" + proc.stderr[-3000:]
    from grpo_core.dist import DistEnv

    for lt in LOSS_TYPES:
        r0 = load_file(str(tmp_path / f"{lt}_rank0.safetensors"))
        r1 = load_file(str(tmp_path / f"{lt}_rank1.safetensors"))
        for k in r0:
            assert torch.equal(r0[k], r1[k]), f"{lt}: {k} differs between ranks"
        single, hist = _train_once(lt, DistEnv())
        ref = {k: v for k, v in single.state_dict().items()}
        moved = max((r0[k] - _initial(k)).abs().max().item() for k in ref if k in r0)
        assert moved > 1e-4, "the step changed nothing; the comparison would be vacuous"
        worst = max((r0[k] - ref[k]).abs().max().item() for k in ref if k in r0)
        assert worst < 1e-6, f"{lt}: 2-rank step differs from the 1-process step by {worst:g}"
        # AdamW is blind to a constant gradient scale; the loss and the (pre-clip) grad norm are not (the VLM norms
        # compute in fp32, hence 1e-6)
        assert r0["loss"].item() == pytest.approx(hist[0]["train/loss"], rel=1e-6)
        assert r0["grad_norm"].item() == pytest.approx(hist[0]["train/grad_norm"], rel=1e-6)
    # SFT shares the update path; its token-mean normaliser is global too
    r0, r1 = (load_file(str(tmp_path / f"sft_rank{r}.safetensors")) for r in (0, 1))
    single, hist = _sft_once(DistEnv())
    ref = single.state_dict()
    assert all(torch.equal(r0[k], r1[k]) for k in r0)
    assert max((r0[k] - ref[k]).abs().max().item() for k in ref) < 1e-9
    assert r0["loss"].item() == pytest.approx(hist[-1]["train/loss"], rel=1e-9)
    assert time.time() - t0 < 120


_INIT: dict = {}


def _initial(key: str) -> torch.Tensor:
    if not _INIT:
        from test_grpo_micro_vlm import ReplayPolicy, build_micro

        _INIT.update(ReplayPolicy(build_micro(seed=1)).state_dict())
    return _INIT[key]


@pytest.mark.parametrize("mode", ["dead", "stuck"])
def test_dead_or_stuck_rank_fails_the_other_fast_with_a_clear_message(tmp_path, mode):
    t0 = time.time()
    proc = _torchrun(mode, tmp_path, timeout=60, extra_env={"TEST_PG_TIMEOUT": "4"})
    elapsed = time.time() - t0
    assert proc.returncode != 0
    assert "rank 0/2: collective 'probe' failed; another rank has probably died" in proc.stderr, proc.stderr[-2000:]
    assert elapsed < 45


def test_a_rank_lost_while_the_group_connects_gives_one_clear_line(monkeypatch, capsys):
    import grpo_core.dist as D

    def lost(*a, **k):
        raise RuntimeError("Gloo connectFullMesh failed with [...] Connection reset by peer\nmore detail")

    monkeypatch.setattr(D, "_ENV", None)
    monkeypatch.setattr(D.dist, "init_process_group", lost)
    monkeypatch.setenv("RANK", "0")
    monkeypatch.setenv("WORLD_SIZE", "2")
    with pytest.raises(RuntimeError) as e:
        D.init_distributed("cpu", timeout_s=5)
    want = ("rank 0/2: setting up the gloo process group failed; another rank has probably died: Gloo connectFullMesh "
            "failed with [...] Connection reset by peer")
    assert str(e.value) == want
    assert capsys.readouterr().err.strip() == want
    assert D._ENV is None  # a failed set-up is not cached


if __name__ == "__main__":
    _worker(sys.argv[1], sys.argv[2])
