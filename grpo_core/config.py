"""Training configs as dataclasses. Every field is documented where it is declared.

`TrainConfig` holds what GRPO and SFT share (optimizer, schedule, precision, distributed, checkpoints, logging);
`GRPOConfig` and `SFTConfig` add their own fields. `from_dict` builds one from a TOML table and names the bad key.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, TypeVar

from grpo_core.losses import BASELINES, LOSS_TYPES, SCALE_REWARDS


@dataclass
class TrainConfig:
    steps: int = 100  # optimizer-level training steps (GRPO: rollout batches; each gives `mu` updates)
    seed: int = 0  # data order, sampling and any model randomness derive from this
    micro_batch_size: int = 8  # rows per forward/backward (GRPO: rounded down to whole groups); no effect on the gradient
    # optimizer and schedule
    lr: float = 1e-6
    weight_decay: float = 0.0  # applied to >= 2-D weights only; norms and biases never decay
    adam_betas: tuple[float, float] = (0.9, 0.999)  # AdamW (beta1, beta2)
    adam_eps: float = 1e-8  # AdamW epsilon
    warmup_steps: int = 0  # linear warmup over this many optimizer updates, then cosine
    min_lr_ratio: float = 0.0  # the cosine ends at lr * min_lr_ratio
    max_grad_norm: float = 1.0  # global L2 clip after the all-reduce; <= 0 disables clipping
    # precision and memory
    bf16: bool = False  # autocast to bfloat16 for forward passes (CPU and GPU); master weights stay fp32
    gradient_checkpointing: bool = False  # asks the policy to recompute activations in backward
    logprob_chunk: int = 1024  # completion tokens per chunk of the LM-head log-softmax
    # distributed
    device: str = "auto"  # auto | cpu | cuda | npu
    dist_timeout_s: float = 600.0  # process-group timeout: a dead or stuck rank fails the others after this
    grad_bucket_mb: float = 25.0  # flat all-reduce bucket size
    fsdp: bool = False  # shard params, grads and optimizer state over the ranks (FSDP2, grpo_core/fsdp.py)
    # checkpoints, logging, guard
    out_dir: str = ""  # run directory (metrics.jsonl, config.json, checkpoints/); "" writes nothing
    save_every: int = 0  # checkpoint every N steps (and at the end); 0 = only at the end when out_dir is set
    keep_last: int = 2  # checkpoints kept; older ones are deleted after a successful save
    resume: bool = True  # continue from the newest complete checkpoint in out_dir when there is one
    progress: bool = True  # tqdm bar on rank 0
    max_consecutive_skips: int = 3  # non-finite loss/grad skips in a row before aborting

    def validate(self) -> None:
        positive = ("steps", "micro_batch_size", "logprob_chunk", "keep_last", "max_consecutive_skips")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"config key {name!r} must be >= 1, got {getattr(self, name)}")
        for name in ("lr", "weight_decay", "adam_eps", "max_grad_norm", "dist_timeout_s", "grad_bucket_mb"):
            _finite(self, name)
        for name in ("seed", "warmup_steps", "save_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"config key {name!r} must be >= 0, got {getattr(self, name)}")
        if self.lr < 0 or self.weight_decay < 0 or not 0.0 <= self.min_lr_ratio <= 1.0:
            raise ValueError("config keys 'lr' and 'weight_decay' must be >= 0 and 'min_lr_ratio' in [0, 1], got "
                             f"{self.lr}, {self.weight_decay}, {self.min_lr_ratio}")
        if len(self.adam_betas) != 2 or not all(0.0 <= b < 1.0 for b in self.adam_betas):
            raise ValueError(f"config key 'adam_betas' must be two numbers in [0, 1), got {list(self.adam_betas)}")
        if not self.adam_eps > 0 or not self.dist_timeout_s > 0 or not self.grad_bucket_mb > 0:
            raise ValueError("config keys 'adam_eps', 'dist_timeout_s' and 'grad_bucket_mb' must be > 0, got "
                             f"{self.adam_eps}, {self.dist_timeout_s}, {self.grad_bucket_mb}")
        if self.device not in DEVICES:
            raise ValueError(f"config key 'device' must be one of {list(DEVICES)}, got {self.device!r}")


DEVICES = ("auto", "cpu", "cuda", "npu")


def _finite(cfg: Any, name: str) -> None:
    """A ValueError naming the key when the float field `name` is NaN or infinite."""
    v = getattr(cfg, name)
    if v is not None and not math.isfinite(v):
        raise ValueError(f"config key {name!r} must be a finite number, got {v}")


@dataclass
class GRPOConfig(TrainConfig):
    prompts_per_step: int = 16  # global prompts per rollout batch (all ranks); the paper's batch 16
    group_size: int = 6  # G completions per prompt; the paper's 6
    mu: int = 1  # optimizer updates per rollout batch (PPO epochs); 1 = on-policy, ratio exactly 1
    max_new_tokens: int = 256  # rollout length cap per completion; a row that reaches it is truncated
    temperature: float = 0.9  # sampling and log-prob temperature (ms-swift default)
    # With a grammar (grpo_train's `grammar`): the sampling and log-prob temperature of the tokens drawn inside its
    # constrained block (every state but free text). Lower than `temperature`, the block is sampled nearer its
    # greedy choice while the free text around it explores as before. None = `temperature` everywhere.
    grammar_temperature: float | None = None
    # The first rollout of every group is the greedy completion (argmax at each token, under the grammar if any), the
    # other G - 1 are sampled; it is scored, normalised and trained like them. The group's baseline then includes the
    # plan an eval decodes, and the update raises or lowers that plan by how it compares with the samples. false: the
    # paper's G sampled rollouts.
    greedy_rollout: bool = False
    top_p: float = 1.0  # nucleus sampling in rollouts; 1.0 = off (log-probs are always of the full softmax)
    top_k: int = 0  # top-k sampling in rollouts; 0 = off
    stop_token_ids: tuple[int, ...] = ()  # a rollout ends at any of these (the recipes pass the end-of-turn token)
    beta: float = 0.04  # k3 KL weight; 0 drops the reference model
    # The k3 term times each token's ratio rho (differentiable, value 1 on-policy): the unbiased reverse-KL gradient
    # of DeepSeek-V3.2, TRL's `use_bias_correction_kl` (on by default in TRL 1.20). false: the k3 term as in
    # DeepSeekMath's GRPO, which Drive-R1 follows. It changes the gradient even at mu = 1.
    kl_ratio_correction: bool = False
    epsilon: float = 0.2  # lower clip: rho >= 1 - epsilon
    epsilon_high: float | None = None  # upper clip: rho <= 1 + epsilon_high; None = epsilon (DAPO uses 0.28)
    log_ratio_clamp: float = 20.0  # |log rho| and |ref - logp| are clamped to this before exp
    loss_type: str = "grpo"  # grpo | dapo | dr_grpo (see losses.loss_denominator)
    scale_rewards: str = "group"  # group | batch | none (mean-only advantage)
    adv_eps: float = 1e-4  # std floor: A = (r - mean) / (std + adv_eps)
    # The advantage's baseline: "mean" (GRPO's) or "median" of the group (or of the stratum); the scale stays the std.
    # Under a median one bad rollout lowers its own advantage without lifting the rest of its group's.
    baseline: str = "mean"
    drop_zero_std_groups: bool = False  # remove groups with all-equal rewards before the train passes
    mask_truncated: bool = False  # completions that hit max_new_tokens get no loss (still counted, as TRL)
    ref_sync_every: int = 0  # copy the policy into the reference every K steps; 0 = never
    # Score the policy on held-out prompts before the first step, every K steps and after the last (grpo_train's
    # eval_fn), logged to OUT_DIR/eval.jsonl. The training reward is measured on a new batch each step, so it mixes
    # what the policy learned with which prompts came up; this is the same prompts every time. 0 = never.
    eval_every: int = 0  # held-out check every K steps (and at the start and end); 0 = off

    @property
    def eps_high(self) -> float:
        return self.epsilon if self.epsilon_high is None else self.epsilon_high

    def validate(self) -> None:
        super().validate()
        for name in ("prompts_per_step", "mu", "max_new_tokens"):
            if getattr(self, name) < 1:
                raise ValueError(f"config key {name!r} must be >= 1, got {getattr(self, name)}")
        if self.eval_every < 0:
            raise ValueError(f"config key 'eval_every' must be >= 0, got {self.eval_every}")
        if self.group_size < 2:
            raise ValueError(f"config key 'group_size' must be >= 2, got {self.group_size}")
        if self.loss_type not in LOSS_TYPES:
            raise ValueError(f"config key 'loss_type' must be one of {LOSS_TYPES}, got {self.loss_type!r}")
        if self.scale_rewards not in SCALE_REWARDS:
            raise ValueError(f"config key 'scale_rewards' must be one of {SCALE_REWARDS}, got {self.scale_rewards!r}")
        if self.baseline not in BASELINES:
            raise ValueError(f"config key 'baseline' must be one of {BASELINES}, got {self.baseline!r}")
        for name in ("temperature", "grammar_temperature", "top_p", "beta", "epsilon", "epsilon_high",
                     "log_ratio_clamp", "adv_eps"):
            _finite(self, name)
        if self.temperature <= 0 or self.epsilon < 0 or self.eps_high < 0 or self.beta < 0:
            raise ValueError("config keys 'temperature' must be > 0 and 'epsilon', 'epsilon_high', 'beta' >= 0")
        if self.epsilon >= 1:
            raise ValueError(f"config key 'epsilon' must be < 1 (the lower clip is rho >= 1 - epsilon, so 1 or more "
                             f"clips nothing), got {self.epsilon}")
        if not 0.0 < self.top_p <= 1.0 or self.top_k < 0:
            raise ValueError(f"config keys 'top_p' must be in (0, 1] and 'top_k' >= 0, got {self.top_p}, {self.top_k}")
        if not self.log_ratio_clamp > 0 or self.adv_eps < 0 or self.ref_sync_every < 0:
            raise ValueError("config keys 'log_ratio_clamp' must be > 0 and 'adv_eps', 'ref_sync_every' >= 0, got "
                             f"{self.log_ratio_clamp}, {self.adv_eps}, {self.ref_sync_every}")
        if self.grammar_temperature is not None and not self.grammar_temperature > 0:
            raise ValueError(f"config key 'grammar_temperature' must be > 0, got {self.grammar_temperature}")


@dataclass
class SFTConfig(TrainConfig):
    batch_size: int = 16  # global (prompt, completion) examples per optimizer step, all ranks together
    lr: float = 1e-5
    number_loss: float = 0.0  # weight of E_p|v - v*| per number (grpo_core/numbers.py; drive-r1: waypoints); 0 = off

    def validate(self) -> None:
        super().validate()
        _finite(self, "number_loss")
        if self.number_loss < 0:
            raise ValueError(f"config key 'number_loss' must be >= 0, got {self.number_loss}")
        if self.batch_size < 1:
            raise ValueError(f"config key 'batch_size' must be >= 1, got {self.batch_size}")


C = TypeVar("C", bound=TrainConfig)


def from_dict(cls: type[C], d: dict[str, Any], where: str = "config") -> C:
    """Build and validate a config from a plain dict (a TOML table). Unknown keys are an error naming them."""
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(d) - set(fields))
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {unknown}; known: {sorted(fields)}")
    kwargs = {}
    for k, v in d.items():
        default = getattr(cls, k, None)
        kwargs[k] = tuple(v) if isinstance(default, tuple) and isinstance(v, list) else v
    try:
        cfg = cls(**kwargs)
        cfg.validate()
    except (TypeError, ValueError) as e:
        raise ValueError(f"{where}: {e}") from None
    return cfg


def to_dict(cfg: TrainConfig) -> dict[str, Any]:
    """The resolved config as JSON-ready values (tuples become lists)."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dataclasses.asdict(cfg).items()}
