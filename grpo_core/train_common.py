"""What the GRPO and SFT loops share: optimizer, schedule, data order, the guarded update, run start and saving."""

from __future__ import annotations

import contextlib
import functools
import json
import math
import os
import re
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch

from grpo_core import checkpoint as ckpt
from grpo_core.config import TrainConfig, to_dict
from grpo_core.dist import DistEnv, all_reduce_grads, all_reduce_sum, broadcast_params, print0
from grpo_core.fsdp import local
from grpo_core.metrics import MetricsLogger


def trainable_params(model: torch.nn.Module) -> list[torch.nn.Parameter]:
    """Trainable parameters, each once (tied weights appear once), in a fixed order on every rank."""
    seen: set[int] = set()
    out = []
    for p in model.parameters():
        if p.requires_grad and id(p) not in seen:
            seen.add(id(p))
            out.append(p)
    return out


def build_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.AdamW:
    """AdamW; weight decay on matrices only (norm gains, biases and scalars never decay)."""
    params = trainable_params(model)
    if not params:
        raise ValueError("the model has no trainable parameters")
    decay = [p for p in params if p.ndim >= 2]
    no_decay = [p for p in params if p.ndim < 2]
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(
        [g for g in groups if g["params"]], lr=cfg.lr, betas=tuple(cfg.adam_betas), eps=cfg.adam_eps, foreach=False
    )


def lr_multiplier(update: int, warmup: int, total: int, min_ratio: float) -> float:
    """Linear warmup to 1 over `warmup` updates, then cosine from 1 to `min_ratio` at update `total`."""
    if update < warmup:
        return (update + 1) / warmup
    progress = min(1.0, (update - warmup) / max(1, total - warmup))
    return min_ratio + (1.0 - min_ratio) * 0.5 * (1.0 + math.cos(math.pi * progress))


def build_scheduler(opt: torch.optim.Optimizer, cfg: TrainConfig, total_updates: int) -> torch.optim.lr_scheduler.LambdaLR:
    fn = functools.partial(lr_multiplier, warmup=cfg.warmup_steps, total=total_updates, min_ratio=cfg.min_lr_ratio)
    return torch.optim.lr_scheduler.LambdaLR(opt, fn)


def stream_take(n_items: int, cursor: int, k: int, seed: int) -> list[int]:
    """Indices of items at positions [cursor, cursor + k) of an endless stream of seeded per-epoch shuffles.

    A pure function of (cursor, seed), so the data position in a checkpoint is one integer.
    """
    if n_items < 1:
        raise ValueError("the dataset is empty")
    out = []
    perm, perm_epoch = None, -1
    for c in range(cursor, cursor + k):
        epoch = c // n_items
        if epoch != perm_epoch:
            perm, perm_epoch = np.random.default_rng([seed, epoch]).permutation(n_items), epoch
        out.append(int(perm[c % n_items]))
    return out


X86_BF16_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})  # /proc/cpuinfo flags of x86 CPUs with bf16 matmul units


def _x86_cpu_flags() -> set[str] | None:
    """The x86 CPU's feature flags from /proc/cpuinfo; None off Linux or on other architectures."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return set(line.partition(":")[2].split())
    except OSError:
        pass
    return None


def _bf16_matmul_faster() -> bool:
    """Time one 256-square matmul in bf16 and in fp32 (best of three each, after a warm-up)."""

    def best(dtype: torch.dtype) -> float:
        a = torch.ones(256, 256, dtype=dtype)
        a @ a
        ts = []
        for _ in range(3):
            t = time.perf_counter()
            a @ a
            ts.append(time.perf_counter() - t)
        return min(ts)

    return best(torch.bfloat16) < best(torch.float32)


@functools.lru_cache(maxsize=None)
def bf16_native(device_type: str) -> bool:
    """Whether bf16 autocast pays on this device type. CUDA: the GPU supports bf16. CPU: an x86 CPU with AMX-BF16
    or AVX512-BF16 (read from /proc/cpuinfo), or elsewhere a bf16 matmul that times faster than fp32. Without such
    units torch emulates bf16: measured on a 2-core AMD EPYC with AVX2 only, a 512-square bf16 matmul took 284 ms
    against 5 ms in fp32, so `make demo` in bf16 would take hours. Other devices (Ascend NPUs): True."""
    if device_type == "cuda":
        return torch.cuda.is_bf16_supported()
    if device_type != "cpu":
        return True
    flags = _x86_cpu_flags()
    if flags is not None:
        return bool(flags & X86_BF16_FLAGS)
    return _bf16_matmul_faster()


@functools.lru_cache(maxsize=None)
def _warn_no_bf16(device_type: str) -> None:
    print(f"note: bf16 = true, but this {device_type} has no native bf16 (on CPUs: AMX-BF16 or AVX512-BF16), where "
          "bf16 runs tens of times slower than fp32; running in fp32 (results differ slightly from a bf16 run)",
          file=sys.stderr)


def fsdp_param_dtype(cfg: TrainConfig, device: torch.device) -> torch.dtype | None:
    """The dtype FSDP gathers parameters in: bf16 when the run computes in bf16 (`autocast` would), else None."""
    return torch.bfloat16 if cfg.bf16 and bf16_native(device.type) else None


def autocast(device: torch.device, enabled: bool):
    """bf16 autocast on the device's type (cpu, cuda, npu); a no-op context when disabled, and when the device has
    no native bf16 (`bf16_native`; a note on stderr says so once per process)."""
    if not enabled:
        return contextlib.nullcontext()
    if not bf16_native(device.type):
        _warn_no_bf16(device.type)
        return contextlib.nullcontext()
    return torch.autocast(device.type, dtype=torch.bfloat16)


@dataclass
class SkipGuard:
    """Counts updates skipped for a non-finite loss or gradient; too many in a row abort the run."""

    max_consecutive: int = 3
    consecutive: int = 0
    total: int = 0

    def record(self, skipped: bool, step: int) -> None:
        if not skipped:
            self.consecutive = 0
            return
        self.consecutive += 1
        self.total += 1
        if self.consecutive >= self.max_consecutive:
            raise RuntimeError(
                f"step {step}: {self.consecutive} updates in a row had a non-finite loss or gradient "
                f"(max_consecutive_skips={self.max_consecutive}); aborting. Check rewards for NaN/inf, lower lr, "
                f"or disable bf16"
            )


def guarded_update(
    env: DistEnv,
    params: list[torch.nn.Parameter],
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    cfg: TrainConfig,
    local_nonfinite: bool,
) -> tuple[float, bool]:
    """All-reduce grads, clip, step unless anything is non-finite on any rank. Returns (grad norm, skipped).

    The schedule advances either way, so lr stays a function of the update index.
    """
    if not cfg.fsdp:  # FSDP reduce-scatters (sums) each gradient in backward
        all_reduce_grads(env, params, cfg.grad_bucket_mb)
    flag = all_reduce_sum(env, torch.tensor([float(local_nonfinite)], device=local(params[0]).device), "nonfinite flag")
    max_norm = cfg.max_grad_norm if cfg.max_grad_norm > 0 else float("inf")
    total = torch.nn.utils.clip_grad_norm_(params, max_norm, foreach=False)
    norm = float(total.full_tensor() if hasattr(total, "full_tensor") else total)
    skipped = bool(flag.item() > 0) or not math.isfinite(norm)
    if not skipped:
        optimizer.step()
    optimizer.zero_grad(set_to_none=True)
    advance_schedule(scheduler)
    return norm, skipped


def advance_schedule(scheduler: torch.optim.lr_scheduler.LRScheduler) -> None:
    """scheduler.step(), without torch's warning when the update before it was skipped on purpose."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=re.escape("Detected call of `lr_scheduler.step()` before"))
        scheduler.step()


@dataclass
class Run:
    """The mutable state of a run that a checkpoint must restore besides model and optimizer."""

    env: DistEnv
    cfg: TrainConfig
    step: int = 0  # completed steps
    cursor: int = 0  # data stream position (global, all ranks)
    guard: SkipGuard = field(default_factory=SkipGuard)
    logger: MetricsLogger | None = None

    def state(self) -> dict[str, Any]:
        return {
            "data_cursor": self.cursor,
            "guard": {"consecutive": self.guard.consecutive, "total": self.guard.total},
            "config": to_dict(self.cfg),
        }


_RESUME_FREE = {"steps", "out_dir", "resume", "progress", "save_every", "keep_last", "eval_every"}  # may change on resume


def config_changes(saved: dict, cfg: TrainConfig) -> list[str]:
    """The keys (outside `_RESUME_FREE`) in which `cfg` differs from a checkpoint's saved config. A key the saved
    config lacks (added to the engine after that run) counts at its default, the value that run had."""
    now, default = to_dict(cfg), to_dict(type(cfg)())
    return sorted(k for k in set(saved) | set(now)
                  if k not in _RESUME_FREE and now.get(k) != saved.get(k, default.get(k)))


def start_run(
    env: DistEnv,
    cfg: TrainConfig,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ref_model: torch.nn.Module | None,
) -> Run:
    """Write the resolved config, resume from the newest complete checkpoint if asked, open the metrics log."""
    run = Run(env, cfg, guard=SkipGuard(cfg.max_consecutive_skips))
    latest = ckpt.latest_checkpoint(cfg.out_dir) if (cfg.out_dir and cfg.resume) else None
    if latest is not None:
        try:
            doc = ckpt.load_checkpoint(env, latest, model, optimizer, scheduler, ref_model)
            run.step, run.cursor = int(doc["step"]), int(doc["data_cursor"])
            run.guard.consecutive, run.guard.total = doc["guard"]["consecutive"], doc["guard"]["total"]
        except (AttributeError, KeyError, TypeError, ValueError, OSError) as e:
            if str(e).startswith(str(latest)):  # load_checkpoint named the file already
                raise
            if isinstance(e, KeyError):
                what = f"missing key {e}"
            else:
                what = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise ValueError(f"{latest}: not a checkpoint this run can resume ({what}); delete it to resume from the "
                             "one before, or set train.resume = false") from None
        print0(f"resumed from {latest} at step {run.step}" + (f"; train.steps is {cfg.steps}, so nothing is left to "
               "train" if run.step >= cfg.steps else ""), env=env)
        changed = config_changes(doc.get("config", {}), cfg)
        if changed:
            print0(f"warning: config differs from the checkpoint's in {changed}; continuing with the new values", env=env)
    elif not cfg.fsdp:  # (fsdp.shard broadcast before sharding)
        # Ranks may have initialised differently; from here on they are one model.
        broadcast_params(env, [p.data for p in model.state_dict().values()])
        if ref_model is not None:
            broadcast_params(env, [p.data for p in ref_model.state_dict().values()])
    if cfg.out_dir and env.is_main:
        Path(cfg.out_dir).mkdir(parents=True, exist_ok=True)
        tmp = Path(cfg.out_dir) / "config.json.tmp"
        tmp.write_text(json.dumps({"type": type(cfg).__name__, **to_dict(cfg)}, indent=1, sort_keys=True))
        os.replace(tmp, Path(cfg.out_dir) / "config.json")
    run.logger = MetricsLogger(env, cfg.out_dir, cfg.steps, run.step, cfg.progress)
    run.logger.truncate_after(run.step)
    return run


def maybe_save(
    run: Run,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ref_model: torch.nn.Module | None,
) -> None:
    cfg = run.cfg
    if not cfg.out_dir:
        return
    due = (cfg.save_every > 0 and run.step % cfg.save_every == 0) or run.step == cfg.steps
    if due:
        ckpt.save_checkpoint(
            run.env, cfg.out_dir, run.step, model, optimizer, scheduler, run.state(), ref_model, cfg.keep_last
        )


def micro_slices(n_rows: int, micro: int) -> Sequence[slice]:
    return [slice(s, min(s + micro, n_rows)) for s in range(0, n_rows, micro)]
