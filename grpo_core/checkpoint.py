"""Checkpoint and resume: tensors in safetensors, everything else in JSON, nothing pickled.

Layout of `RUN/checkpoints/step-00000042/`:
    model.safetensors        policy weights (tied weights stored once, safetensors.torch.save_model)
    ref_model.safetensors    frozen reference (only when there is one; it may have been synced since the start)
    optimizer.safetensors    optimizer state tensors, keyed `state.<param index>.<name>`
    (under FSDP, `train.fsdp`: model_rank<r>, ref_model_rank<r> and optimizer_rank<r>.safetensors instead, each
    rank's own shards, keyed the same; such a checkpoint resumes at the same world size, as every checkpoint does)
    state.json               step, data position, scheduler state, optimizer param groups, the resolved config
    rng_rank<r>.safetensors  per-rank torch/CUDA/numpy RNG tensors
    rng_rank<r>.json         per-rank python/numpy RNG scalars

A checkpoint is written into `.tmp-step-XXXXXXXX/` and renamed to `step-XXXXXXXX/` only when every file is on disk,
so a write killed midway leaves a `.tmp-` directory that `latest_checkpoint` never returns (and the next save
removes). After a successful save only the newest `keep_last` checkpoints are kept.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, load_model, save_file, save_model

from grpo_core.dist import DistEnv, barrier
from grpo_core.fsdp import is_sharded, like, local

_STEP_DIR = re.compile(r"^step-(\d{8})$")


def _write_json(path: Path, obj: Any) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w") as f:
        json.dump(obj, f, indent=1, sort_keys=True)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _umask() -> int:
    mask = os.umask(0)  # reading it means setting it: set it back at once
    os.umask(mask)
    return mask


def _read_json(path: Path) -> Any:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}:{e.lineno}: invalid JSON: {e.msg}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not UTF-8 text") from None


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


# --- RNG ------------------------------------------------------------------------------------------------------


def rng_state() -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """This process's torch / CUDA / numpy / python RNG states, split into tensors and JSON scalars."""
    tensors = {"torch": torch.get_rng_state()}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"cuda.{i}"] = s
    kind, keys, pos, has_gauss, cached = np.random.get_state()
    tensors["numpy.keys"] = torch.from_numpy(keys.astype(np.int64))
    py = random.getstate()
    scalars = {"numpy": [kind, int(pos), int(has_gauss), float(cached)], "python": [py[0], list(py[1]), py[2]]}
    return tensors, scalars


def set_rng_state(tensors: dict[str, torch.Tensor], scalars: dict[str, Any]) -> None:
    torch.set_rng_state(tensors["torch"])
    cuda = [tensors[k] for k in sorted(k for k in tensors if k.startswith("cuda."))]
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all(cuda)
    kind, pos, has_gauss, cached = scalars["numpy"]
    np.random.set_state((kind, tensors["numpy.keys"].numpy().astype(np.uint32), pos, has_gauss, cached))
    version, internal, gauss = scalars["python"]
    random.setstate((version, tuple(internal), gauss))


# --- optimizer ------------------------------------------------------------------------------------------------


def _optimizer_split(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"state.{pid}.{k}"] = local(v).detach().contiguous().cpu()
            else:
                scalars.setdefault(str(pid), {})[k] = v
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()} for g in sd["param_groups"]]
    return tensors, {"param_groups": groups, "scalar_state": scalars}


def _optimizer_join(tensors: dict[str, torch.Tensor], meta: dict[str, Any],
                    opt: torch.optim.Optimizer) -> dict[str, Any]:
    """The state dict `opt.load_state_dict` takes; a sharded parameter's state is made a DTensor like it again."""
    params = [p for g in opt.param_groups for p in g["params"]]
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        _, pid, name = key.split(".", 2)
        p = params[int(pid)]
        state.setdefault(int(pid), {})[name] = like(v, p) if v.shape == local(p).shape else v
    for pid, st in meta["scalar_state"].items():
        state.setdefault(int(pid), {}).update(st)
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if isinstance(g.get("betas"), list):
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    return {"state": state, "param_groups": groups}


# --- sharded weights (FSDP) -----------------------------------------------------------------------------------


def _local_weights(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    """This rank's shard of every parameter (tied ones once, under their first name)."""
    return {n: local(p).detach().contiguous().cpu() for n, p in model.named_parameters()}


@torch.no_grad()
def _load_local_weights(model: torch.nn.Module, tensors: dict[str, torch.Tensor], path: Path) -> None:
    params = dict(model.named_parameters())
    if set(params) != set(tensors):
        raise ValueError(f"{path}: holds {sorted(set(tensors) ^ set(params))[:4]} where the model does not, or "
                         "the other way round")
    for n, p in params.items():
        local(p).copy_(tensors[n])


# --- save / find / load ---------------------------------------------------------------------------------------


def checkpoint_root(run_dir: str | Path) -> Path:
    return Path(run_dir) / "checkpoints"


def list_checkpoints(run_dir: str | Path) -> list[tuple[int, Path]]:
    """Complete checkpoints, oldest first. Temp dirs of interrupted writes are never listed."""
    root = checkpoint_root(run_dir)
    if not root.is_dir():
        return []
    found = []
    for p in root.iterdir():
        m = _STEP_DIR.match(p.name)
        if m and p.is_dir() and (p / "state.json").is_file():
            found.append((int(m.group(1)), p))
    return sorted(found)


def latest_checkpoint(run_dir: str | Path) -> Path | None:
    found = list_checkpoints(run_dir)
    return found[-1][1] if found else None


def save_checkpoint(
    env: DistEnv,
    run_dir: str | Path,
    step: int,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    state: dict[str, Any],
    ref_model: torch.nn.Module | None = None,
    keep_last: int = 2,
) -> Path:
    """Write one checkpoint collectively (every rank calls this; each writes its RNG, rank 0 the rest).

    `state` is JSON data (data position, resolved config, ...) stored in state.json beside step and scheduler.
    Assumes all ranks see `run_dir` (one machine, or a shared filesystem).
    """
    root = checkpoint_root(run_dir)
    final = root / f"step-{step:08d}"
    tmp = root / f".tmp-step-{step:08d}"
    if env.is_main:
        root.mkdir(parents=True, exist_ok=True)
        for stale in root.glob(".tmp-step-*"):
            shutil.rmtree(stale)
        tmp.mkdir()
    barrier(env, "checkpoint: temp dir")
    rng_t, rng_s = rng_state()
    save_file(rng_t, str(tmp / f"rng_rank{env.rank}.safetensors"))
    _write_json(tmp / f"rng_rank{env.rank}.json", rng_s)
    sharded = is_sharded(model)
    opt_t, opt_meta = _optimizer_split(optimizer) if (sharded or env.is_main) else ({}, {})
    if sharded:  # every rank writes its own shards
        save_file(_local_weights(model), str(tmp / f"model_rank{env.rank}.safetensors"))
        if ref_model is not None:
            save_file(_local_weights(ref_model), str(tmp / f"ref_model_rank{env.rank}.safetensors"))
        save_file(opt_t, str(tmp / f"optimizer_rank{env.rank}.safetensors"))
    barrier(env, "checkpoint: rng written")
    if env.is_main:
        if not sharded:
            save_model(model, str(tmp / "model.safetensors"))
            if ref_model is not None:
                save_model(ref_model, str(tmp / "ref_model.safetensors"))
            save_file(opt_t, str(tmp / "optimizer.safetensors"))
        doc = {
            "step": step,
            "world_size": env.world_size,
            "fsdp": sharded,
            "scheduler": scheduler.state_dict(),
            "optimizer": opt_meta,
            **state,
        }
        _write_json(tmp / "state.json", doc)  # written last: its presence marks the directory complete
        mode = 0o666 & ~_umask()
        for f in tmp.iterdir():
            os.chmod(f, mode)  # safetensors writes its files private; a plain open would not have
            with open(f, "rb") as fh:
                os.fsync(fh.fileno())
        _fsync_dir(tmp)
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
        _fsync_dir(root)
        for _, old in list_checkpoints(run_dir)[:-keep_last]:
            shutil.rmtree(old)
    barrier(env, "checkpoint: committed")
    return final


def load_checkpoint(
    env: DistEnv,
    path: str | Path,
    model: torch.nn.Module,
    optimizer: torch.optim.Optimizer,
    scheduler: torch.optim.lr_scheduler.LRScheduler,
    ref_model: torch.nn.Module | None = None,
) -> dict[str, Any]:
    """Restore everything `save_checkpoint` wrote (this rank's RNG included). Returns the state.json contents."""
    path = Path(path)
    doc = _read_json(path / "state.json")
    if doc.get("world_size") != env.world_size:
        raise ValueError(
            f"{path / 'state.json'}: checkpoint was written by world_size {doc.get('world_size')}, "
            f"this run has {env.world_size}; per-rank RNG and data shards would not line up"
        )
    if bool(doc.get("fsdp")) != is_sharded(model):
        raise ValueError(f"{path / 'state.json'}: written with fsdp = {bool(doc.get('fsdp'))}, this run has "
                         f"fsdp = {is_sharded(model)}; resume with the setting it was written with")
    suffix = f"_rank{env.rank}" if doc.get("fsdp") else ""
    device = local(next(model.parameters())).device
    for m, name in ((model, "model"), (ref_model, "ref_model")):
        if m is None:
            continue
        f = path / f"{name}{suffix}.safetensors"
        if not f.is_file():
            raise ValueError(f"{f}: missing" + ("; the run has a reference model (beta > 0) but the checkpoint not"
                                                  if name == "ref_model" else ""))
        if suffix:
            _load_local_weights(m, _load_tensors(f, path), f)
        else:
            try:
                load_model(m, str(f), strict=True, device=str(device))
            except SafetensorError as e:
                raise _unreadable(f, path, e) from None
            except RuntimeError as e:  # missing / unexpected keys, or a tensor of another shape
                raise ValueError(f"{f}: does not fit this run's model ({_first_problem(e)}); it was written by "
                                 "another model: use another train.out_dir, or set train.resume = false") from None
    opt_file = path / f"optimizer{suffix}.safetensors"
    try:
        optimizer.load_state_dict(_optimizer_join(_load_tensors(opt_file, path), doc["optimizer"], optimizer))
    except (KeyError, ValueError, RuntimeError) as e:
        if str(e).startswith(str(opt_file)):
            raise
        raise ValueError(f"{opt_file}: does not fit this run's optimizer ({_first_problem(e)})") from None
    scheduler.load_state_dict(doc["scheduler"])
    rng_file = path / f"rng_rank{env.rank}.safetensors"
    if not rng_file.is_file():
        raise ValueError(f"{rng_file}: missing RNG state for rank {env.rank}")
    set_rng_state(_load_tensors(rng_file, path), _read_json(path / f"rng_rank{env.rank}.json"))
    return doc


def _load_tensors(f: Path, checkpoint: Path) -> dict[str, torch.Tensor]:
    """safetensors.load_file, with a file that is cut short or not safetensors named in a ValueError."""
    try:
        return load_file(str(f))
    except (SafetensorError, OSError) as e:
        raise _unreadable(f, checkpoint, e) from None


def _unreadable(f: Path, checkpoint: Path, e: Exception) -> ValueError:
    return ValueError(f"{f}: not a readable safetensors file ({e}); delete {checkpoint} to resume from the "
                      "checkpoint before it, or set train.resume = false")


def _first_problem(e: Exception) -> str:
    """The first specific line of a torch load error (its first line is only a heading)."""
    lines = [ln.strip() for ln in str(e).splitlines() if ln.strip()]
    return (lines[1] if len(lines) > 1 else lines[0] if lines else type(e).__name__).rstrip(".")
