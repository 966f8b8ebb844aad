"""`train.fsdp = true` (FSDP2 over 2 CPU ranks, gloo) trains exactly what replicated training does: GRPO steps on
the micro VLM (rollouts, the sharded reference's KL, mu = 2 updates) and SFT steps give the weights, losses and
grad norms of a 1-process run over the same prompts; each rank holds only its shards; a run resumed from a sharded
checkpoint (with activation checkpointing, which re-gathers each layer in backward) ends where a straight
one-process run does; a replicated checkpoint cannot be resumed sharded.

The model runs in float64, as in test_dist_grpo.py, so that only the parallel math is compared.

This file is also the torchrun worker: `python -m torch.distributed.run --nproc_per_node 2 test_fsdp.py OUT`.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file, save_file

HERE = Path(__file__).resolve().parent


class Stop(Exception):
    pass


def _grpo(env, stop_in_step: int | None = None, frozen_vit: bool = False, **kw):
    from test_grpo_micro_vlm import ReplayPolicy, build_micro, make_prompts, micro_cfg, reward_fn

    from grpo_core.grpo import grpo_train

    calls = {"n": 0}

    def stopping_reward(prompts, comp, g):  # every rank scores once per step, so all stop in the same step
        calls["n"] += 1
        if calls["n"] == stop_in_step:
            raise Stop
        return reward_fn(prompts, comp, g)

    vlm = build_micro(seed=1).double()
    if frozen_vit:
        vlm.vision_model.requires_grad_(False)
        vlm.mlp1.requires_grad_(False)
    policy = ReplayPolicy(vlm)  # per-prompt sampling seeds: which rank holds a prompt does not matter
    cfg = micro_cfg(**{"steps": 2, **kw})
    hist = grpo_train(policy, make_prompts(4, seed=2, dtype=torch.float64), stopping_reward, cfg, env=env)
    return policy, hist


def _sft_examples():
    g = torch.Generator().manual_seed(7)
    from vlm import VLMPrompt

    return [(VLMPrompt(torch.randint(4, 60, (int(n),), generator=g).tolist()),
             torch.randint(4, 60, (int(m),), generator=g).tolist())
            for n, m in zip(torch.randint(5, 12, (16,), generator=g), torch.randint(3, 9, (16,), generator=g))]


def _sft(env, fsdp: bool, bf16: bool = False):
    from test_grpo_micro_vlm import build_micro

    from grpo_core.config import SFTConfig
    from grpo_core.sft import sft_train

    model = build_micro(seed=3)
    model = model if bf16 else model.double()  # bf16 runs keep fp32 master weights
    cfg = SFTConfig(steps=3, batch_size=8, micro_batch_size=3, lr=3e-3, progress=False, device="cpu", fsdp=fsdp,
                    bf16=bf16)
    return model, sft_train(model, _sft_examples(), cfg, env=env)


def _native_bf16():
    """bf16 as if this CPU had it natively (the engine otherwise runs fp32 here), for the mixed-precision path; in
    the torchrun worker only (a test uses monkeypatch)."""
    import grpo_core.train_common as tc

    tc.bf16_native = lambda device_type: True


def _save(model, hist, path, env, extra=None):
    from grpo_core.fsdp import full_state_dict, local

    state = full_state_dict(model)  # collective
    if env.rank == 0:
        tensors = {k: v.clone().contiguous() for k, v in state.items()}
        tensors["loss"] = torch.tensor([h["train/loss"] for h in hist], dtype=torch.float64)
        tensors["grad_norm"] = torch.tensor([h["train/grad_norm"] for h in hist], dtype=torch.float64)
        save_file({**tensors, **(extra or {})}, str(path))
    # what this rank holds: the parameters' local elements against their full sizes
    held = sum(local(p).numel() for p in model.parameters())
    return held, sum(p.numel() for p in model.parameters())


def _worker(out: str) -> None:
    torch.set_num_threads(1)
    from grpo_core.dist import init_distributed

    env = init_distributed("cpu", timeout_s=60)
    out = Path(out)
    policy, hist = _grpo(env, fsdp=True)
    held, full = _save(policy, hist, out / "grpo.safetensors", env)
    if env.rank == 0:
        save_file({"held": torch.tensor([held]), "full": torch.tensor([full])}, str(out / "held.safetensors"))
    model, hist = _sft(env, fsdp=True)
    _save(model, hist, out / "sft.safetensors", env)
    # bf16: parameters gathered in bf16, the sharded master weights fp32
    _native_bf16()
    model, hist = _sft(env, fsdp=True, bf16=True)
    from grpo_core.fsdp import gathered, local

    with gathered(model):
        gathered_dtype = model.language_model.model.layers[0].mlp.up_proj.weight.dtype
    master = local(model.language_model.model.layers[0].mlp.up_proj.weight).dtype
    _save(model, hist, out / "sft_bf16.safetensors", env,
          {"dtypes": torch.tensor([gathered_dtype == torch.bfloat16, master == torch.float32])})
    # resume: a 2-step run saves after step 1 and stops in step 2; a second run resumes it and does step 2
    run = out / "resume"
    try:
        _grpo(env, stop_in_step=2, fsdp=True, out_dir=str(run), save_every=1, gradient_checkpointing=True)
        raise AssertionError("the run did not stop")
    except Stop:
        pass
    policy, hist = _grpo(env, fsdp=True, out_dir=str(run), save_every=1, gradient_checkpointing=True)
    _save(policy, hist, out / "resumed.safetensors", env)
    # a frozen ViT's features are cached across the step's passes, as without FSDP: the ViT runs for the rollout's
    # prompts and once more for the reference (a copy with its own encoder under FSDP), not in every pass
    from vlm import VLM

    calls = {"n": 0}
    vit = VLM.vit_features

    def counted(self, pixels):
        calls["n"] += 1
        return vit(self, pixels)

    VLM.vit_features = counted
    _grpo(env, fsdp=True, frozen_vit=True)
    VLM.vit_features = vit
    if env.rank == 0:
        save_file({"vit_calls": torch.tensor([calls["n"]])}, str(out / "vit_calls.safetensors"))
    # a replicated checkpoint, then a sharded resume: refused
    _grpo(env, out_dir=str(out / "plain"), steps=1)  # replicated
    try:
        _grpo(env, fsdp=True, out_dir=str(out / "plain"))
    except ValueError as e:
        if env.rank == 0:
            (out / "refused.txt").write_text(str(e))


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    out = tmp_path_factory.mktemp("fsdp")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    env["PYTHONPATH"] = os.pathsep.join([str(HERE.parent), str(HERE), env.get("PYTHONPATH", "")])
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           str(HERE / "test_fsdp.py"), str(out)]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return out


def _compare(got: dict, model, hist, tol: float):
    ref = model.state_dict()
    worst = max((got[k] - ref[k]).abs().max().item() for k in ref)
    assert worst < tol, worst
    assert got["loss"].tolist() == pytest.approx([h["train/loss"] for h in hist], rel=1e-6)
    assert got["grad_norm"].tolist() == pytest.approx([h["train/grad_norm"] for h in hist], rel=1e-6)


def test_fsdp_grpo_equals_one_process_and_each_rank_holds_half(ran):
    from test_grpo_micro_vlm import ReplayPolicy, build_micro

    from grpo_core.dist import DistEnv

    got = load_file(str(ran / "grpo.safetensors"))
    single, hist = _grpo(DistEnv())
    start = ReplayPolicy(build_micro(seed=1).double()).state_dict()
    assert max((got[k] - start[k]).abs().max().item() for k in start) > 1e-4  # it trained: not a vacuous match
    _compare(got, single, hist, 1e-6)
    held = load_file(str(ran / "held.safetensors"))
    assert held["held"].item() <= 0.55 * held["full"].item()  # sharded, not replicated


def test_fsdp_sft_equals_one_process(ran):
    from grpo_core.dist import DistEnv

    single, hist = _sft(DistEnv(), fsdp=False)
    _compare(load_file(str(ran / "sft.safetensors")), single, hist, 1e-9)


def test_fsdp_bf16_gathers_bf16_and_trains_like_autocast(ran, monkeypatch):
    """Under train.bf16 the sharded run gathers bf16 parameters (master weights fp32) and its losses follow a
    one-process bf16-autocast run to bf16's precision."""
    from grpo_core.dist import DistEnv

    got = load_file(str(ran / "sft_bf16.safetensors"))
    assert got["dtypes"].tolist() == [True, True]
    monkeypatch.setattr("grpo_core.train_common.bf16_native", lambda device_type: True)  # this process only
    single, hist = _sft(DistEnv(), fsdp=False, bf16=True)
    assert got["loss"].tolist() == pytest.approx([h["train/loss"] for h in hist], rel=2e-2)
    assert got["loss"][0] > got["loss"][-1]  # it learns
    fp32 = load_file(str(ran / "sft.safetensors"))["loss"]
    assert (got["loss"] - fp32.float()).abs().max() > 0  # bf16 really computed something else than fp64


def test_fsdp_resume_ends_where_a_straight_run_does(ran):
    from grpo_core.dist import DistEnv

    got = load_file(str(ran / "resumed.safetensors"))
    single, hist = _grpo(DistEnv())
    ref = single.state_dict()
    assert max((got[k] - ref[k]).abs().max().item() for k in ref) < 1e-6
    assert got["loss"].tolist() == pytest.approx([hist[1]["train/loss"]], rel=1e-6)  # the resumed run's one step
    assert "written with fsdp = False, this run has fsdp = True" in (ran / "refused.txt").read_text()


def test_fsdp_frozen_vit_features_are_reused(ran):
    calls = int(load_file(str(ran / "vit_calls.safetensors"))["vit_calls"])
    assert 1 <= calls <= 2 * 2, calls  # 2 steps: at most the rollout's prompts and the reference, per step


def test_fsdp_needs_torchrun():
    from grpo_core.dist import DistEnv

    with pytest.raises(ValueError, match="train.fsdp = true shards over ranks: run under torchrun"):
        _sft(DistEnv(), fsdp=True)


if __name__ == "__main__":
    _worker(sys.argv[1])
