"""FSDP2 (`torch.distributed.fsdp.fully_shard`) for models that do not fit one device (`train.fsdp = true`).

Parameters, gradients and optimizer state are sharded over the ranks: each unit the policy names
(`policy.fsdp_setup()`, the VLM's decoder layers) is one all-gather group, and the root holds the rest (embeddings,
head, norms, projector, ViT). FSDP's collectives must come in the same order on every rank, so every rank must run
the same units the same number of times: the policy's setup turns off data-dependent passes, batches must split
evenly (`check_even`), and the no-grad passes run with every unit gathered. The engine's other parts stay as they are:

  * The policy's entry points (`policy.fsdp_forward_methods`: prepare, generate, completion_hidden) are registered
    as forward methods, so the root's parameters are gathered when they run; each unit gathers its own in its
    forward and backward. `output_embedding()` is read after `completion_hidden`, while the root is gathered.
  * The gradient reduce-scatter sums over ranks (divide factor 1), as `dist.all_reduce_grads` does for replicated
    training: the engine divides by the global token count itself. So an FSDP step equals a replicated one.
  * Generation gathers every unit once for the whole rollout (`gathered`), not once per decoded token.
  * Checkpoints hold each rank's shards (`grpo_core.checkpoint`); the finished model is gathered in full
    (`full_state_dict`) for `save_pretrained`.

Under `train.bf16` (where the device has native bf16) parameters are gathered and computed in bf16 and gradients
reduced in fp32; the sharded master weights stay fp32. Otherwise they are gathered in their own dtype.
"""

from __future__ import annotations

import contextlib
from typing import Any, Iterator

import torch
from torch import nn

from grpo_core.dist import DistEnv, broadcast_params


def _api():
    from torch.distributed.fsdp import FSDPModule, fully_shard, register_fsdp_forward_method

    return FSDPModule, fully_shard, register_fsdp_forward_method


def is_sharded(model: Any) -> bool:
    return isinstance(model, _api()[0])


def check_even(n: int, env: DistEnv, key: str) -> None:
    """FSDP needs the same passes on every rank: `key`'s n rows must split evenly over the ranks."""
    if n % env.world_size:
        raise ValueError(f"train.fsdp = true needs {key} ({n}) to be a multiple of the {env.world_size} ranks, so that "
                         "every rank runs the same passes")


def shard(model: nn.Module, env: DistEnv, param_dtype: torch.dtype | None = None) -> nn.Module:
    """fully_shard `model` in place: each unit `model.fsdp_setup()` returns, then the root. Every rank must hold the
    same weights first; rank 0's are broadcast before sharding to make sure.

    param_dtype (bf16 under `train.bf16` where the device has it): parameters are gathered and computed in it and
    gradients reduced in fp32 (FSDP's MixedPrecisionPolicy), halving the all-gather volume; the sharded master
    weights and the optimizer stay fp32. None: gathered in their own dtype."""
    fsdp_module, fully_shard, register = _api()
    from torch.distributed.fsdp import MixedPrecisionPolicy
    if not env.distributed:
        raise ValueError("train.fsdp = true shards over ranks: run under torchrun with 2 or more processes")
    if not hasattr(model, "fsdp_setup"):
        raise ValueError(f"train.fsdp = true but {type(model).__name__} has no fsdp_setup()")
    if is_sharded(model):
        return model
    from torch.distributed.device_mesh import init_device_mesh

    broadcast_params(env, [t.data for t in model.state_dict().values()])
    mesh = init_device_mesh(env.device.type, (env.world_size,))
    # Inputs are left as they are: FSDP would otherwise rebuild the policy's context objects to cast their floats.
    mp = MixedPrecisionPolicy(param_dtype=param_dtype, reduce_dtype=torch.float32 if param_dtype else None,
                              cast_forward_inputs=False)
    for unit in model.fsdp_setup():
        fully_shard(unit, mesh=mesh, mp_policy=mp)
    fully_shard(model, mesh=mesh, mp_policy=mp)
    model.set_reduce_scatter_unused_params(True)  # a root parameter one rank did not use (the ViT) sends zeros
    for m in model.modules():
        if isinstance(m, fsdp_module):
            m.set_gradient_divide_factor(1.0)  # sum, as all_reduce_grads does; the loss is already a global mean
            m.set_force_sum_reduction_for_comms(True)  # plain SUM, which every backend has (gloo lacks PREMUL_SUM)
    for name in getattr(model, "fsdp_forward_methods", ()):
        register(model, name)
    return model


@contextlib.contextmanager
def gathered(model: Any) -> Iterator[None]:
    """Every FSDP unit of `model` gathered for the duration (generation decodes token by token; without this each
    token would all-gather every layer again). A no-op for an unsharded model."""
    if not is_sharded(model):
        yield
        return
    fsdp_module = _api()[0]
    units = [m for m in model.modules() if isinstance(m, fsdp_module)]
    for m in units:
        m.set_reshard_after_forward(False, recurse=False)
        m.unshard()
    try:
        yield
    finally:
        for m in units:
            m.reshard()
            # back to fully_shard's defaults: a unit reshards after its forward, the root does not
            m.set_reshard_after_forward(m is not model, recurse=False)


def full_state_dict(model: nn.Module) -> dict[str, torch.Tensor]:
    """The whole model's weights as plain CPU tensors on rank 0 ({} on the others); collective for a sharded
    model. An unsharded model's own state_dict."""
    if not is_sharded(model):
        return model.state_dict()
    from torch.distributed.checkpoint.state_dict import StateDictOptions, get_model_state_dict

    return get_model_state_dict(model, options=StateDictOptions(full_state_dict=True, cpu_offload=True))


def local(t: torch.Tensor) -> torch.Tensor:
    """This rank's shard of a DTensor; a plain tensor as it is."""
    return t.to_local() if hasattr(t, "to_local") else t


def like(value: torch.Tensor, param: torch.Tensor) -> torch.Tensor:
    """`value` (a local shard read back from disk) as a tensor of `param`'s kind: a DTensor with its mesh and
    placements when `param` is one."""
    if not hasattr(param, "device_mesh"):
        return value
    from torch.distributed.tensor import DTensor

    return DTensor.from_local(value.to(local(param).device), param.device_mesh, param.placements, run_check=False,
                              shape=param.shape, stride=param.stride())
