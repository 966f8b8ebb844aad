"""NaN/Inf guard: a non-finite reward or gradient skips the update (weights and optimizer untouched) and is
logged; training goes on. Too many skips in a row abort with a clear message."""

import math

import pytest
import torch

from grpo_core.config import GRPOConfig
from grpo_core.dist import DistEnv
from grpo_core.grpo import grpo_train
from grpo_core.toy import ToyPolicy

PROMPTS = [[1, i, i + 1] for i in range(2, 10)]


def _cfg(**kw):
    base = dict(steps=4, prompts_per_step=2, group_size=4, max_new_tokens=5, lr=1e-2, beta=0.0, progress=False,
                device="cpu", micro_batch_size=8)
    base.update(kw)
    return GRPOConfig(**base)


def _snapshotting_reward(policy, nan_steps, snaps):
    def reward(prompts, comp, g):
        snaps.append(torch.cat([p.detach().reshape(-1).clone() for p in policy.parameters()]))
        r = (comp.ids % 3 == 0).float().mean(1)
        if len(snaps) in nan_steps:
            r[1] = float("nan")
        return r, {"mod3": r}

    return reward


def test_nan_reward_skips_the_update_and_training_goes_on(tmp_path):
    torch.manual_seed(0)
    policy = ToyPolicy()
    snaps = []
    hist = grpo_train(policy, PROMPTS, _snapshotting_reward(policy, {2}, snaps), _cfg(out_dir=str(tmp_path)),
                      env=DistEnv())
    assert [m["train/skipped"] for m in hist] == [0.0, 1.0, 0.0, 0.0]
    assert math.isnan(hist[1]["reward/total_mean"])  # logged as it came
    # snaps[k] = weights at the start of step k+1: step 1 moved them, step 2 (skipped) did not, step 3 did
    assert not torch.equal(snaps[0], snaps[1])
    assert torch.equal(snaps[1], snaps[2])
    assert not torch.equal(snaps[2], snaps[3])
    assert all(math.isfinite(v) for v in torch.cat([p.reshape(-1) for p in policy.parameters()]).tolist())
    logged = (tmp_path / "metrics.jsonl").read_text().splitlines()
    assert len(logged) == 4 and '"train/skipped": 1.0' in logged[1]


def test_nan_gradient_skips_the_update():
    torch.manual_seed(1)
    policy = ToyPolicy()
    calls = {"n": 0}

    def poison(grad):  # the 2nd backward pass (step 2, one micro-batch per step) gets an inf gradient
        calls["n"] += 1
        return grad * float("inf") if calls["n"] == 2 else grad

    policy.blocks[0].qkv.weight.register_hook(poison)
    snaps = []
    hist = grpo_train(policy, PROMPTS, _snapshotting_reward(policy, set(), snaps), _cfg(), env=DistEnv())
    assert [m["train/skipped"] for m in hist] == [0.0, 1.0, 0.0, 0.0]
    assert not math.isfinite(hist[1]["train/grad_norm"])
    assert torch.equal(snaps[1], snaps[2]) and not torch.equal(snaps[2], snaps[3])


def test_consecutive_skips_abort_with_a_clear_message():
    torch.manual_seed(2)
    policy = ToyPolicy()
    with pytest.raises(RuntimeError, match=r"2 updates in a row had a non-finite loss or gradient"):
        grpo_train(policy, PROMPTS, _snapshotting_reward(policy, {1, 2, 3, 4}, []),
                   _cfg(max_consecutive_skips=2), env=DistEnv())
