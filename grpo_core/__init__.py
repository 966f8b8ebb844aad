"""grpo_core: a hand-written GRPO and SFT engine on raw torch, with explicit torch.distributed data parallelism.

It trains anything that implements `grpo_core.policy.Policy`; it does not know what the model is for.

    env = init_distributed()                      # torchrun env -> process group; plain python -> world size 1
    model = build_my_policy().to(env.device)
    grpo_train(model, prompts, reward_fn, GRPOConfig(...), env=env)
    sft_train(model, [(prompt, completion_ids), ...], SFTConfig(...), env=env)

See grpo_core/README.md for the loss normalisations, the distributed design and the checkpoint layout.
"""

from grpo_core.config import GRPOConfig, SFTConfig, TrainConfig, from_dict, to_dict
from grpo_core.dist import DistEnv, init_distributed, print0, shutdown
from grpo_core.grpo import grpo_train
from grpo_core.policy import Completions, Policy, SamplingParams
from grpo_core.sft import sft_train

__all__ = [
    "GRPOConfig", "SFTConfig", "TrainConfig", "from_dict", "to_dict", "DistEnv", "init_distributed", "print0",
    "shutdown", "grpo_train", "sft_train", "Completions", "Policy", "SamplingParams",
]
