"""The small interface between grpo_core and a model.

grpo_core never imports a model package. Anything that provides these methods can be trained: the drive-r1 VLM
(`vlm.VLM`), or a toy model in a test. Row `p * G + g` of every completion batch belongs to prompt `p`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, Sequence

import torch


@dataclass
class SamplingParams:
    max_new_tokens: int = 256
    temperature: float = 0.9  # ms-swift's GRPO default, which the paper used
    top_p: float = 1.0
    top_k: int = 0  # 0 = off
    greedy: bool = False
    stop_token_ids: tuple[int, ...] = ()  # EOS and stop tokens; generation of a row ends on the first one
    # A token automaton the policy's generate masks every row by (`vlm.grammar.TokenGrammar`: `allowed` [S, V] bool
    # and `states(ids)` [B, Tc] long). grpo_core then computes every log-prob under the same mask.
    grammar: Any = None
    # With a grammar: the temperature of tokens drawn in any of its states but free text (state 0), in sampling and
    # in every log-prob. None = `temperature` everywhere.
    grammar_temperature: float | None = None
    # Sampling only: the first row of every group is the greedy completion (argmax at each token, under the grammar),
    # the others are drawn; every row's log-probs are those of the tempered policy (GRPOConfig.greedy_rollout).
    greedy_first: bool = False


@dataclass
class Completions:
    ids: torch.Tensor  # [B, Tc] long; positions after the end hold pad ids
    mask: torch.Tensor  # [B, Tc] bool; True on generated tokens, the stop token included
    logprobs: torch.Tensor  # [B, Tc] float32; log-prob of each token under the sampling distribution, 0 on pad
    lengths: torch.Tensor  # [B] long; number of generated tokens
    finished: torch.Tensor  # [B] bool; True = 'stop' (hit a stop token), False = 'length' (ran out of budget)


class Policy(Protocol):
    """What grpo_core needs from a model (an nn.Module)."""

    def prepare(self, prompts: Sequence[Any]) -> Any:
        """Encode a batch of prompts once (token ids, images) into an opaque context.

        Frozen vision features are computed here, once per prompt, and reused by every later pass.
        """

    def generate(
        self, ctx: Any, group_size: int, params: SamplingParams, generator: torch.Generator | None = None
    ) -> Completions:
        """Sample `group_size` completions per prompt; each prompt's prefix is prefilled once. With
        `params.grammar` set, every token must be drawn from the logits masked by it (what the log-prob passes
        recompute); a policy that cannot do that must raise rather than ignore it."""

    def completion_hidden(
        self, ctx: Any, prompt_index: torch.Tensor, completion_ids: torch.Tensor, completion_mask: torch.Tensor
    ) -> torch.Tensor:
        """Final hidden states that predict each completion token: [B, Tc, H].

        prompt_index: [B] long, which prompt of `ctx` each row continues. Shared prefixes are computed once.
        Grad flows when grad is enabled.
        """

    def output_embedding(self) -> torch.Tensor:
        """The LM head weight [V, H]; log-probs are computed from hidden states in chunks against it."""


def prefetch(policy: Any, prompts: Sequence[Any]) -> None:
    """Ask `policy` to start loading `prompts`' inputs in the background, if it can (an optional
    `prefetch(prompts)` method: the VLM reads the next batch's images while this step computes)."""
    fn = getattr(policy, "prefetch", None)
    if fn is not None:
        fn(prompts)
