"""`drive-r1 train grpo --config FILE.toml [--set key=value ...]`: GRPO from an SFT model with the four rewards.

The reward is `rewards.compute_rewards` on the decoded completions: trajectory (T), format (F), repetition
penalty (R) and meta-action (M), each switchable and weighted under `[rewards]`, so the paper's ablation rows
(T&F, +R, +M) are configs. `[train]` holds the engine's settings (grpo_core.config.GRPOConfig); the defaults are
the paper's: G = 6, beta = 0.04, epsilon = 0.2, temperature 0.9, loss_type grpo.

Writes OUT/model, OUT/config.toml and OUT/train/metrics.jsonl (and OUT/train/eval.jsonl, the held-out check, with
`train.eval_every`). Runs unchanged under `torchrun --nproc_per_node N`.
"""

from __future__ import annotations

import sys
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import torch

from data.cot import LONG_LABELS, cot_mode_of
from data.schema import LATERAL, LONGITUDINAL, read_samples
from drive_r1.config import ConfigError
from drive_r1.recipes.common import (
    DataSection,
    DrivePrompt,
    ImageStore,
    ModelSection,
    build_or_load,
    check_out_keeps_init,
    decode_completions,
    finish_run,
    note_recipe,
    parse_recipe_args,
    plan_prompt,
    rank_zero,
    require,
    resolved_toml,
    stop_token_ids,
    tokenizer_grammar,
)
from drive_r1.recipes.evaluate import generate_predictions
from grpo_core.config import GRPOConfig
from grpo_core.dist import init_distributed, rank_seed, reduce_sums, shard_range
from grpo_core.fsdp import local
from grpo_core.grpo import grpo_train
from grpo_core.policy import Completions, SamplingParams
from grpo_core.rollout import BlockCredit
from rewards import RewardConfig, compute_rewards
from rewards.cli import score_predictions
from rewards.parse import Parsed, parse_many
from rewards.rewards import parse_meta_action
from vlm import Tokenizer


@dataclass
class GRPORecipe:
    out: str = ""  # run directory: model/, config.toml, train/metrics.jsonl
    cot: bool = True  # prompt for reasoning (<think>) before the trajectory; false for a no-CoT policy
    # Draw rollouts with the <trajectory> block under its grammar (vlm.grammar) and train the masked policy: every
    # log-prob, ratio and KL is that of the grammar-masked distribution. Not the paper's; evaluate such a model with
    # `drive-r1 eval --constrain-trajectory`, the policy it was trained as.
    constrain_trajectory: bool = False  # sample and train the grammar-masked policy (not the paper's)
    # Compare each rollout only with its group's rollouts of the same CoT mode (long: it names "Traffic knowledge:";
    # grpo_core.losses.group_advantages' strata). Not the paper's. Sampled long CoTs score below short ones, so plain
    # GRPO turns a fast-and-slow model short on the hard scenes, where it plans worse after a short CoT (README).
    stratify_cot_mode: bool = False  # advantages within each group's long / short CoT rollouts (not the paper's)
    # With constrain_trajectory, how the waypoint tokens (those drawn inside the grammar) are credited; the CoT
    # tokens keep the group's advantage of the total. Neither is the paper's (docs/EXPERIMENTS.md, "GRPO's greedy
    # plans run faster"). stratify_waypoints: against only the group's rollouts whose CoT reached the same
    # meta-action (grpo_core.rollout.BlockCredit), so a plan that follows a wrong decision well is not pushed off
    # the numbers that decision implies. waypoint_reward = "plan": by the terms the waypoints decide (trajectory,
    # and collision when on) instead of the total; the others are fixed before the waypoints are written.
    stratify_waypoints: bool = False  # waypoint advantages within the group's rollouts of one meta-action
    waypoint_reward: str = "total"  # "total" | "plan": the reward the waypoint tokens are judged by
    # The KL term's weight on the token that chooses the CoT mode: the first " Traffic" (the long CoT's first label)
    # or " Ego" (the short CoT's) of each completion; every other token keeps weight 1. Not the paper's. With strata
    # the long mode's log-odds still fell on every val scene (docs/EXPERIMENTS.md, "The branch token"); a weight of 30 cut the
    # fall to a third in one draw.
    mode_kl_weight: float = 1.0  # beta times this on the mode token's KL; 1 = the plain KL everywhere
    # With constrain_trajectory: the KL term's weight on every waypoint token (drawn inside the grammar), to hold the
    # numbers a CoT leads to near the start's while the CoT learns. Not the paper's.
    waypoint_kl_weight: float = 1.0  # beta times this on the waypoint tokens' KL; 1 = the plain KL
    # The held-out check (`train.eval_every` > 0): greedy plans for the first `eval_limit` samples of `data.val`,
    # decoded as the policy is trained (the grammar with constrain_trajectory), scored with this run's rewards, the
    # paper's four and L2 / collision (ST-P3), into OUT/train/eval.jsonl.
    eval_limit: int = 100  # samples of data.val in each held-out check (0 = all)
    # With eval_samples = G > 0 each check also draws G completions per held-out scene as the rollouts are drawn
    # (train.temperature, the grammar, train.grammar_temperature) and logs their mean reward under this run's rewards
    # as eval/sampled_reward_total: GRPO's own objective on scenes it does not train on. The draws are seeded the
    # same in every check, so two checks differ only by the policy. The greedy plans can stay level while this rises
    # (docs/EXPERIMENTS.md, "A cooler waypoint list, and 90 steps").
    eval_samples: int = 0  # completions per held-out scene for eval/sampled_reward_total (0 = off)
    model: ModelSection = field(default_factory=ModelSection)  # model.init: the stage-2 SFT checkpoint
    data: DataSection = field(default_factory=DataSection)  # data.train: the prompts (planning samples)
    rewards: RewardConfig = field(default_factory=RewardConfig)  # T / F / R / M (+ optional C) switches and weights
    train: GRPOConfig = field(default_factory=lambda: GRPOConfig(lr=1e-5, steps=50, prompts_per_step=16),
                              metadata={"help": "the GRPO engine (grpo_core.config.GRPOConfig)"})


def cot_mode_strata(parsed: Sequence[Parsed]) -> np.ndarray:
    """[B] int: 1 where the completion's reasoning is a long CoT, 0 for a short one or none."""
    return np.array([cot_mode_of(p.think) == "long" for p in parsed], dtype=np.int64)


def mode_token_ids(tok: Tokenizer) -> list[int]:
    """The ids of " Traffic" and " Ego", the first words of the long and short CoT after the fact line; each must be
    one token of this tokenizer (a clear error otherwise)."""
    out = []
    for label in (LONG_LABELS[0], LONG_LABELS[-1]):
        word = " " + label.split()[0]
        ids = tok.encode("." + word)[1:]  # after a full stop, as after the fact line
        if len(ids) != 1 or tok.decode(ids) != word:
            raise ConfigError(f"mode_kl_weight needs {word!r} to be one token of this tokenizer; it is {len(ids)} tokens")
        out.append(ids[0])
    return out


def mode_kl_weights(ids: torch.Tensor, gen_mask: torch.Tensor, mode_ids: Sequence[int], weight: float) -> torch.Tensor:
    """[B, Tc] float: `weight` at each row's first generated token among `mode_ids`, 1 elsewhere."""
    hit = torch.isin(ids, torch.as_tensor(list(mode_ids), device=ids.device)) & gen_mask  # [B, Tc]
    first = hit & (hit.long().cumsum(1) == 1)
    return 1.0 + (weight - 1.0) * first.float()


META_ACTION_IDS = {pair: i for i, pair in enumerate((a, b) for a in LATERAL for b in LONGITUDINAL)}


def meta_action_strata(parsed: Sequence[Parsed]) -> np.ndarray:
    """[B] int: the (lateral, longitudinal) pair the reasoning states, one id per pair (META_ACTION_IDS); a row that
    states none gets an id of its own (-1 - row), so it is compared with no other."""
    return np.array([META_ACTION_IDS.get(parse_meta_action(p.think), -1 - i) for i, p in enumerate(parsed)],
                    dtype=np.int64)


PLAN_TERMS = ("trajectory", "collision")  # the reward terms the waypoints decide; the rest is fixed before them


def waypoint_kl_weights(weight: float, then=None):
    """kl_weight_fn: `weight` on each token drawn inside the grammar (state != 0), 1 elsewhere; times `then`'s."""
    def fn(ids: torch.Tensor, gen_mask: torch.Tensor, states: torch.Tensor) -> torch.Tensor:
        w = torch.where(states != 0, weight, 1.0)
        return w if then is None else w * then(ids, gen_mask, states)
    return fn


def make_reward_fn(tok: Tokenizer, cfg: RewardConfig, stratify_cot_mode: bool = False,
                   stratify_waypoints: bool = False, waypoint_reward: str = "total"):
    weights = cfg.weights()

    def reward_fn(prompts: Sequence[DrivePrompt], completions: Completions, group_size: int):
        parsed = parse_many(decode_completions(tok, completions))  # once, for the rewards and the strata
        samples = [p.sample for p in prompts for _ in range(group_size)]  # row p*G+g belongs to prompt p
        total, comps = compute_rewards(parsed, samples, cfg)
        total = np.asarray(total, dtype=np.float64)
        strata = cot_mode_strata(parsed) if stratify_cot_mode else None
        if not stratify_waypoints and waypoint_reward == "total":
            return (total, comps, strata) if stratify_cot_mode else (total, comps)
        plan = None if waypoint_reward == "total" else sum(weights[c] * comps[c] for c in PLAN_TERMS if weights[c])
        return total, comps, strata, BlockCredit(meta_action_strata(parsed) if stratify_waypoints else None, plan)

    return reward_fn


def make_eval_fn(tok: Tokenizer, samples: Sequence, recipe: GRPORecipe, env):
    """The held-out check for `grpo_train(eval_fn=...)`: every rank generates a shard of `samples` greedily and
    gathers the rest, so the scores are the same on every rank. Keys: eval/n (samples), eval/l2_avg,
    eval/collision_avg (%), eval/parse_failures, eval/reward_<component> and eval/reward_total (this run's rewards),
    eval/paper_reward_total (T + F + R + M at weight 1, the results table's reward column)."""
    paper = RewardConfig(require_think=recipe.rewards.require_think)
    batch = recipe.train.prompts_per_step * recipe.train.group_size  # a rollout's rows: its memory fits

    sampled = sampled_reward_fn(tok, samples, recipe, env) if recipe.eval_samples else None

    def eval_fn(policy) -> dict[str, float]:
        preds = generate_predictions(policy, tok, samples, recipe.cot, batch_size=batch,
                                     max_new_tokens=recipe.train.max_new_tokens, env=env, desc="held-out check",
                                     constrain=recipe.constrain_trajectory, progress=recipe.train.progress)
        texts = [(p["id"], p["text"]) for p in preds]
        ours = score_predictions(samples, texts, reward_config=recipe.rewards)
        out = {"eval/n": len(samples), "eval/l2_avg": ours["l2"]["avg"],
               "eval/collision_avg": ours["collision"]["avg"], "eval/parse_failures": ours["parse_failures"]}
        out.update({f"eval/reward_{k}": v for k, v in ours["rewards"].items()})
        # the same texts under the paper's four (predictions come back in sample order); L2 and collision once
        paper_total, _ = compute_rewards(parse_many([p["text"] for p in preds]), samples, paper)
        out["eval/paper_reward_total"] = float(np.mean(paper_total))
        if sampled is not None:
            out["eval/sampled_reward_total"] = sampled(policy)
        return {k: float("nan") if v is None else v for k, v in out.items()}

    return eval_fn


def sampled_reward_fn(tok: Tokenizer, samples: Sequence, recipe: GRPORecipe, env):
    """policy -> the mean reward (this run's rewards) of `recipe.eval_samples` completions per sample, drawn as
    GRPO's rollouts are; the same on every rank. Each rank draws for its own share of the samples (the ranks hold
    equal shares, for FSDP), in batches of a rollout's size, each batch's generator seeded by its position."""
    g = recipe.eval_samples
    if len(samples) % env.world_size:
        raise ConfigError(f"eval_samples: the {len(samples)} held-out samples (eval_limit) must split evenly over the "
                          f"{env.world_size} ranks")
    share = shard_range(len(samples), env)
    reward_fn = make_reward_fn(tok, recipe.rewards)
    per_batch = max(1, recipe.train.prompts_per_step // max(env.world_size, 1))

    built: dict = {}  # the prompts, grammar and sampling params, made at the first check and reused by the rest

    def build(policy) -> dict:
        device = local(policy.output_embedding()).device  # a plain tensor or, under FSDP, a DTensor
        images = ImageStore.for_model(policy)
        grammar = tokenizer_grammar(tok, policy.cfg.waypoint_decimals).to(device) if recipe.constrain_trajectory \
            else None
        params = SamplingParams(max_new_tokens=recipe.train.max_new_tokens, temperature=recipe.train.temperature,
                                top_p=recipe.train.top_p, top_k=recipe.train.top_k,
                                stop_token_ids=tuple(recipe.train.stop_token_ids), grammar=grammar,
                                grammar_temperature=recipe.train.grammar_temperature)
        batches = [(lo, [plan_prompt(s, tok, policy, images, cot=recipe.cot)
                         for s in samples[lo : min(lo + per_batch, share[1])]])
                   for lo in range(share[0], share[1], per_batch)]
        return {"device": device, "params": params, "batches": batches}

    def sampled(policy) -> float:
        if not built:
            built.update(build(policy))
        device, params = built["device"], built["params"]
        total, n = 0.0, 0
        for lo, chunk in built["batches"]:
            # seeded by the batch's position only: every check draws alike (not a training step's seed)
            gen = torch.Generator(device=device).manual_seed(rank_seed(recipe.train.seed, 2**31 - 1, lo))
            comp = policy.generate(policy.prepare(chunk), g, params, gen)
            rewards = reward_fn(chunk, comp, g)[0]
            total, n = total + float(np.sum(rewards)), n + len(rewards)
        r = reduce_sums(env, {"s": total, "n": n})
        return r["s"] / max(r["n"], 1)

    return sampled


def fit_context(recipe: GRPORecipe, prompts: list[DrivePrompt], model, say: bool = True) -> list[DrivePrompt]:
    """The prompts that leave room in the model's context for `train.max_new_tokens` (after the trajectory's
    position jump, if the model has one); how many were left out is said on stderr (`say`: rank 0 only), and a
    run with none left is a one-line error naming the key, before any step."""
    ctx, new = model.cfg.lm.max_position_embeddings, recipe.train.max_new_tokens
    room = ctx - new - max(model.cfg.jump_position, 0)
    fit = [p for p in prompts if len(p.input_ids) <= room]
    if not fit:
        raise ConfigError(f"config key 'train.max_new_tokens': {new} new tokens after any prompt of "
                          f"{recipe.data.train} pass the model's context of {ctx} tokens; lower it")
    if say and len(fit) < len(prompts):
        first = next(p for p in prompts if len(p.input_ids) > room)
        print(f"{recipe.data.train}: {len(prompts) - len(fit)} prompts left out, whose {new} new tokens "
              f"(train.max_new_tokens) would pass the model's context of {ctx} tokens (first: sample "
              f"{first.sample.id})", file=sys.stderr)
    return fit


def run(recipe: GRPORecipe) -> list[dict]:
    require(recipe.out, "out")
    check_out_keeps_init(recipe.out, recipe.model.init)
    if not recipe.model.init:
        raise ConfigError("config key 'model.init' must name the SFT checkpoint GRPO starts from")
    recipe.rewards.require_think = recipe.cot and recipe.rewards.require_think
    if not any(recipe.rewards.weights().values()):
        raise ConfigError("config keys under [rewards]: every reward is switched off or weighted 0, so every "
                          "advantage would be 0 and GRPO would learn nothing")
    if recipe.waypoint_reward not in ("total", "plan"):
        raise ConfigError(f"config key 'waypoint_reward' must be 'total' or 'plan', got {recipe.waypoint_reward!r}")
    if (recipe.stratify_waypoints or recipe.waypoint_reward != "total") and not (recipe.constrain_trajectory
                                                                                 and recipe.cot):
        key = "stratify_waypoints" if recipe.stratify_waypoints else "waypoint_reward"
        raise ConfigError(f"config key '{key}' needs constrain_trajectory = true (the waypoints are the tokens drawn "
                          "inside the grammar) and cot = true (a CoT before them)")
    if recipe.waypoint_reward == "plan" and not any(recipe.rewards.weights()[c] for c in PLAN_TERMS):
        raise ConfigError("config key 'waypoint_reward' = 'plan' needs rewards.trajectory or rewards.collision on")
    samples = read_samples(require(recipe.data.train, "data.train"), check_images=True)
    if recipe.data.limit:
        samples = samples[: recipe.data.limit]
    env = init_distributed(recipe.train.device, recipe.train.dist_timeout_s)
    model, tok = build_or_load(recipe.model, [])
    model.to(env.device)
    if not recipe.train.stop_token_ids:
        recipe.train.stop_token_ids = stop_token_ids(tok)
    vocab = model.cfg.lm.vocab_size
    outside = [i for i in recipe.train.stop_token_ids if not 0 <= i < vocab]
    if outside:
        raise ConfigError(f"config key 'train.stop_token_ids': {outside} not in this model's vocabulary (0 to {vocab - 1})")
    images = ImageStore.for_model(model)
    prompts = fit_context(recipe, [plan_prompt(s, tok, model, images, cot=recipe.cot) for s in samples], model,
                          env.is_main)
    given_out_dir = recipe.train.out_dir  # saved as given: a derived one would pin a copied config to this run
    recipe.train.out_dir = given_out_dir or f"{recipe.out}/train"
    grammar = tokenizer_grammar(tok, model.cfg.waypoint_decimals).to(env.device) if recipe.constrain_trajectory else None
    reward_fn = make_reward_fn(tok, recipe.rewards, recipe.stratify_cot_mode, recipe.stratify_waypoints,
                               recipe.waypoint_reward)
    kl_weight_fn = None
    if recipe.mode_kl_weight != 1.0:
        if recipe.mode_kl_weight < 0 or not recipe.cot or recipe.train.beta == 0:
            raise ConfigError("config key 'mode_kl_weight' must be >= 0, for a CoT policy (cot = true) with a KL term "
                              "(train.beta > 0)")
        ids, w = mode_token_ids(tok), recipe.mode_kl_weight
        kl_weight_fn = lambda c_ids, c_mask, _states: mode_kl_weights(c_ids, c_mask, ids, w)  # noqa: E731
    if recipe.waypoint_kl_weight != 1.0:
        if recipe.waypoint_kl_weight < 0 or grammar is None or recipe.train.beta == 0:
            raise ConfigError("config key 'waypoint_kl_weight' must be >= 0, with constrain_trajectory = true (the "
                              "waypoints are the tokens drawn inside the grammar) and a KL term (train.beta > 0)")
        kl_weight_fn = waypoint_kl_weights(recipe.waypoint_kl_weight, kl_weight_fn)
    eval_fn = None
    if recipe.eval_limit < 0:
        raise ConfigError(f"config key 'eval_limit' must be >= 0, got {recipe.eval_limit}")
    if recipe.eval_samples < 0:
        raise ConfigError(f"config key 'eval_samples' must be >= 0, got {recipe.eval_samples}")
    if recipe.train.eval_every:
        val = read_samples(require(recipe.data.val, "data.val"), check_images=True)
        eval_fn = make_eval_fn(tok, val[: recipe.eval_limit] if recipe.eval_limit else val, recipe, env)
    note_recipe(recipe, given_out_dir, env)  # every check passed: the run writes from here on
    history = grpo_train(model, prompts, reward_fn, recipe.train, env, grammar=grammar, kl_weight_fn=kl_weight_fn,
                         eval_fn=eval_fn)
    finish_run(env, model, tok, recipe.out, resolved_toml(recipe, given_out_dir))
    return history


def main(argv: list[str]) -> int:
    recipe = parse_recipe_args("drive-r1 train grpo", __doc__.split("\n\n")[0], GRPORecipe, argv)
    history = run(recipe)
    if rank_zero() and history:
        first, last = history[0], history[-1]
        print(f"grpo: {len(history)} steps, reward/total {first.get('reward/total_mean', float('nan')):.3f} -> "
              f"{last.get('reward/total_mean', float('nan')):.3f}; model in {recipe.out}/model")
    return 0
