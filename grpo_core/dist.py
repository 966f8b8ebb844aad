"""Data parallelism on torch.distributed, written out: one init, bucketed gradient all-reduce, metric reduction.

One code path: under torchrun (RANK, WORLD_SIZE, LOCAL_RANK set) a process group is created with the backend that
matches the device (nccl on CUDA, hccl on Ascend NPU through torch_npu, gloo on CPU). A plain `python` run gets
world size 1 and every collective below returns its input untouched. Every collective goes through `_collective`,
which turns a timeout or a dead peer into one clear RuntimeError naming the rank and the operation.
"""

from __future__ import annotations

import datetime
import importlib.util
import os
import sys
from dataclasses import dataclass
from typing import Iterable

import numpy as np
import torch
import torch.distributed as dist


@dataclass
class DistEnv:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")
    backend: str | None = None  # None when world_size == 1 (no process group)
    timeout_s: float = 600.0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


_ENV: DistEnv | None = None


def _npu_available() -> bool:
    if importlib.util.find_spec("torch_npu") is None:
        return False
    import torch_npu  # noqa: F401  (registers the 'npu' device and the hccl backend)

    return bool(torch.npu.is_available())


def pick_device(requested: str, local_rank: int) -> torch.device:
    """'auto' -> cuda:LOCAL_RANK, else npu:LOCAL_RANK, else cpu. 'cpu' / 'cuda' / 'npu' force one."""
    if requested == "auto":
        requested = "cuda" if torch.cuda.is_available() else ("npu" if _npu_available() else "cpu")
    if requested == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("config key 'train.device': 'cuda' requested but torch sees no CUDA device")
        if local_rank >= torch.cuda.device_count():
            raise ValueError(f"config key 'train.device': local rank {local_rank} but only "
                             f"{torch.cuda.device_count()} CUDA device(s); start at most that many processes a node")
        torch.cuda.set_device(local_rank)
        return torch.device("cuda", local_rank)
    if requested == "npu":
        if not _npu_available():
            raise ValueError("config key 'train.device': 'npu' requested but torch_npu is not importable or "
                             "sees no NPU")
        torch.npu.set_device(local_rank)
        return torch.device("npu", local_rank)
    if requested == "cpu":
        return torch.device("cpu")
    raise ValueError(f"device must be auto, cpu, cuda or npu, got {requested!r}")


BACKENDS = {"cuda": "nccl", "npu": "hccl", "cpu": "gloo"}


def init_distributed(device: str = "auto", timeout_s: float = 600.0) -> DistEnv:
    """Read the torchrun environment once and set up the process group. Idempotent: later calls return the first."""
    global _ENV
    if _ENV is not None:
        return _ENV
    try:
        rank = int(os.environ.get("RANK", "0"))
        world = int(os.environ.get("WORLD_SIZE", "1"))
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError as e:
        raise ValueError(f"RANK / WORLD_SIZE / LOCAL_RANK must be integers: {e}") from None
    dev = pick_device(device, local_rank)
    backend = None
    if world > 1:
        backend = BACKENDS[dev.type]
        kwargs = {"device_id": dev} if dev.type == "cuda" else {}
        try:
            dist.init_process_group(backend, timeout=datetime.timedelta(seconds=timeout_s), **kwargs)
        except (RuntimeError, dist.DistError) as e:  # a rank that died while the group was being connected
            msg = (f"rank {rank}/{world}: setting up the {backend} process group failed; another rank has probably "
                   f"died: {str(e).splitlines()[0] if str(e) else type(e).__name__}")
            print(msg, file=sys.stderr, flush=True)
            raise RuntimeError(msg) from e
    _ENV = DistEnv(rank, world, local_rank, dev, backend, timeout_s)
    return _ENV


def shutdown() -> None:
    """Destroy the process group (if any) so the next init starts clean."""
    global _ENV
    if _ENV is not None and _ENV.distributed and dist.is_initialized():
        dist.destroy_process_group()
    _ENV = None


def print0(*args, env: DistEnv | None = None, **kwargs) -> None:
    """print on rank 0 only."""
    if env is None or env.is_main:
        print(*args, **kwargs)


def _collective(env: DistEnv, name: str, fn) -> None:
    try:
        fn()
    except (RuntimeError, dist.DistError) as e:  # DistBackendError / timeouts are RuntimeError subclasses
        msg = (
            f"rank {env.rank}/{env.world_size}: collective '{name}' failed; another rank has probably died or is "
            f"stuck (process-group timeout {env.timeout_s:g}s): {str(e).splitlines()[0] if str(e) else type(e).__name__}"
        )
        print(msg, file=sys.stderr, flush=True)
        raise RuntimeError(msg) from e


def all_reduce_sum(env: DistEnv, t: torch.Tensor, name: str = "all_reduce") -> torch.Tensor:
    """In-place SUM over ranks; returns t."""
    if env.distributed:
        _collective(env, name, lambda: dist.all_reduce(t, op=dist.ReduceOp.SUM))
    return t


def all_reduce_max(env: DistEnv, t: torch.Tensor, name: str = "all_reduce_max") -> torch.Tensor:
    if env.distributed:
        _collective(env, name, lambda: dist.all_reduce(t, op=dist.ReduceOp.MAX))
    return t


def barrier(env: DistEnv, name: str = "barrier") -> None:
    if env.distributed:
        _collective(env, name, dist.barrier)


def broadcast_params(env: DistEnv, params: Iterable[torch.Tensor]) -> None:
    """Copy rank 0's values into every rank (start, or after a resume, from one identical state)."""
    if not env.distributed:
        return
    for i, p in enumerate(params):
        _collective(env, f"broadcast param {i}", lambda p=p: dist.broadcast(p.data, src=0))


def _buckets(tensors: list[torch.Tensor], bucket_bytes: int) -> list[list[torch.Tensor]]:
    out: list[list[torch.Tensor]] = []
    cur: list[torch.Tensor] = []
    size = 0
    for t in tensors:
        if cur and (size + t.numel() * t.element_size() > bucket_bytes or t.dtype != cur[0].dtype):
            out.append(cur)
            cur, size = [], 0
        cur.append(t)
        size += t.numel() * t.element_size()
    if cur:
        out.append(cur)
    return out


def all_reduce_grads(env: DistEnv, params: list[torch.nn.Parameter], bucket_mb: float = 25.0) -> None:
    """SUM every trainable parameter's gradient over ranks, in flat buckets of about `bucket_mb` MiB.

    A SUM, not a mean: each rank's loss is already divided by the global (all-rank) denominator of the step, so
    the summed gradient is the gradient of the full-batch loss for every aggregation. A parameter that got no
    gradient on this rank takes part as zeros, so all ranks send buckets of the same layout.
    """
    for p in params:
        if p.grad is None:
            p.grad = torch.zeros_like(p)
    if not env.distributed:
        return
    grads = [p.grad for p in params]
    for bi, bucket in enumerate(_buckets(grads, int(bucket_mb * 2**20))):
        flat = torch.cat([g.reshape(-1) for g in bucket])
        all_reduce_sum(env, flat, name=f"grad bucket {bi}")
        offset = 0
        for g in bucket:
            g.copy_(flat[offset : offset + g.numel()].view_as(g))
            offset += g.numel()


def reduce_sums(env: DistEnv, sums: dict[str, float]) -> dict[str, float]:
    """SUM a dict of scalars over ranks in one collective. Every rank must pass the same keys."""
    keys = sorted(sums)
    if not env.distributed:
        return {k: float(sums[k]) for k in keys}
    t = torch.tensor([float(sums[k]) for k in keys], dtype=torch.float64, device=env.device)
    all_reduce_sum(env, t, name=f"metrics ({len(keys)} keys)")
    return dict(zip(keys, t.tolist()))


def rank_seed(seed: int, step: int, rank: int) -> int:
    """A sampling seed that differs per rank and per step, and needs no state to resume."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(1)[0])


def shard_range(n_items: int, env: DistEnv) -> tuple[int, int]:
    """The contiguous [start, end) block of `n_items` prompts this rank owns; whole prompts, so whole groups."""
    if n_items % env.world_size:
        raise ValueError(f"prompts per step ({n_items}) must be divisible by the world size ({env.world_size})")
    per = n_items // env.world_size
    return env.rank * per, (env.rank + 1) * per
