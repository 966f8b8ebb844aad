"""The `<trajectory>` grammar: the character automaton against the format writer and the parser, the token
automaton over a hand vocabulary, and constrained sampling from a random model, every output checked by the
independent parser (`rewards.parse.parse_output`)."""

from __future__ import annotations

import random

import pytest
import torch
from vlm_testlib import tiny_tokenizer

from data.text import TRAJ_CLOSE, TRAJ_OPEN, format_trajectory
from drive_r1.recipes.common import stop_token_ids, tokenizer_grammar
from rewards.parse import parse_output
from vlm import VLM, VLMPrompt, encode_prompt, preset
from vlm.grammar import FREE, trajectory_grammar, waypoint_automaton
from vlm.sampler import SamplingParams


def _accepts(text: str, decimals: int = 2) -> bool:
    trans, start, accept = waypoint_automaton(decimals=decimals)
    cur = start
    for ch in text:
        cur = trans.get((cur, ch))
        if cur is None:
            return False
    return cur == accept


def test_automaton_accepts_what_the_writer_writes_and_nothing_malformed():
    rng = random.Random(0)
    for _ in range(200):
        pts = [(rng.uniform(-999, 999), rng.uniform(-60, 60)) for _ in range(6)]
        body = format_trajectory(pts)[len(TRAJ_OPEN) : -len(TRAJ_CLOSE)]
        assert _accepts(body), body
    good = "[(6.12, -0.19), (13.19, -0.43), (19.19, -1.43), (27.41, -2.43), (34.43, -2.43), (34.00, 0.00)]"
    assert _accepts(good)
    for bad in [
        good.replace("(34.00, 0.00)", "(34.00)"),  # a point without its y (seen in the 21-min demo's long CoT)
        good.replace("27.41", "27.29.00"),
        good.replace(", (34.00, 0.00)", ""),  # five points
        good.replace("]", ", (1.00, 1.00)]"),  # seven
        good.replace("6.12", "6.1"),  # one decimal
        good.replace("6.12", "1006.12"),  # four integer digits: past the parser's 1000 m
        good.replace("-0.19", "--0.19"),
        good[:-1],  # unclosed
    ]:
        assert not _accepts(bad), bad


@pytest.mark.parametrize("decimals", [1, 3])
def test_automaton_takes_the_checkpoints_decimals_and_only_those(decimals):
    rng = random.Random(decimals)
    for _ in range(100):
        pts = [(rng.uniform(-999, 999), rng.uniform(-60, 60)) for _ in range(6)]
        body = format_trajectory(pts, decimals)[len(TRAJ_OPEN) : -len(TRAJ_CLOSE)]
        assert _accepts(body, decimals), body
        assert not _accepts(body, 2), body  # every number has the wrong count of digits after the point
    frac = "5" * decimals
    one = f"[(6.{frac}, -0.{frac})" + "".join(f", ({k}.{frac}, 0.{frac})" for k in range(5)) + "]"
    assert _accepts(one, decimals)
    assert not _accepts(one.replace(f"6.{frac}", f"6.{frac}5", 1), decimals)  # one digit too many
    assert not _accepts(one.replace(f"6.{frac}", "6.", 1), decimals)  # none


# A hand vocabulary: specials, then pieces that split the list in different places.
PIECES = ["<pad>", TRAJ_OPEN, TRAJ_CLOSE, "<|im_end|>", "[(", "[", "(", "6", ".", "12", "1", "2", ",", ", ", " -",
          "-", "0", "),", ")", " (", ")]", "]", " ", "x", "00", ".5", "123", "1234", "a.b"]


def test_token_automaton_over_a_hand_vocabulary():
    g = trajectory_grammar(PIECES, 1, 2, stop_ids=[3, 0])
    ids = {p: i for i, p in enumerate(PIECES)}
    assert g.allowed[FREE].tolist() == [i != 2 for i in range(len(PIECES))]  # free text: all but </trajectory>
    state = g.advance(torch.tensor([FREE]), torch.tensor([1]))  # <trajectory>
    allowed = {PIECES[i] for i in g.allowed[state[0]].nonzero()[:, 0].tolist()}
    assert allowed == {"[(", "["}
    # Walk a valid list token by token; at each step the next token must be allowed.
    body = ["[(", "6", ".", "12", ", ", "-", "0", ".", "12", "),"] + [" (", "1", ".", "00", ",", " -", "1", ".",
                                                                       "12", "),"] * 4
    body += [" (", "123", ".", "00", ", ", "0", ".", "00", ")]"]
    for piece in body:
        i = ids[piece]
        assert bool(g.allowed[state[0], i]), piece
        state = g.advance(state, torch.tensor([i]))
    assert {PIECES[i] for i in g.allowed[state[0]].nonzero()[:, 0].tolist()} == {TRAJ_CLOSE}
    state = g.advance(state, torch.tensor([2]))
    assert set(g.allowed[state[0]].nonzero()[:, 0].tolist()) == {0, 3}  # only a stop token after it
    # Never allowed inside the list: text, a four-digit integer, a token with a letter.
    inside = g.allowed[1:-2]
    for piece in ("x", "1234", "a.b", "<pad>", TRAJ_OPEN):
        assert not bool(inside[:, ids[piece]].any()), piece


def test_a_dead_end_is_pruned():
    # This vocabulary has "),", but no ")", ")]" or "]": the sixth point can never close. Pruning then forbids every
    # path towards it, back to the start, and building the grammar is an error rather than a stranded row.
    pieces = ["<pad>", TRAJ_OPEN, TRAJ_CLOSE, "[(", "1", ".", "00", ", ", "),", " ("]
    with pytest.raises(ValueError, match="cannot write the waypoint list"):
        trajectory_grammar(pieces, 1, 2, stop_ids=[0])


def _model(seed: int = 0):
    tok = tiny_tokenizer()
    cfg = preset("micro", vocab_size=tok.vocab_size)
    cfg.img_context_token_id, cfg.pad_token_id = tok.img_context_id, tok.pad_id
    torch.manual_seed(seed)
    return VLM(cfg).init_weights(std=0.1).eval(), tok


def _forced_block_grammar(tok):
    g = tokenizer_grammar(tok)
    g.allowed[FREE] = False  # test only: the block opens at once, so that every row is constrained
    g.allowed[FREE, tok.token_id(TRAJ_OPEN)] = True
    return g


def test_constrained_sampling_from_a_random_model_always_parses():
    model, tok = _model()
    g = _forced_block_grammar(tok)
    ids = encode_prompt(tok, [{"role": "user", "content": "plan the next three seconds"}], 0)
    ctx = model.prepare([VLMPrompt(ids, None), VLMPrompt(ids[:-3], None)])
    stops = stop_token_ids(tok)
    free = model.generate(ctx, 8, SamplingParams(max_new_tokens=80, temperature=1.0, stop_token_ids=stops),
                          torch.Generator().manual_seed(0))
    texts = tok.decode_batch(free.ids.tolist())
    assert not any(parse_output(t).status == "ok" for t in texts)  # unconstrained, a random model writes noise
    # The list is at most 1 + 6 * 18 + 5 * 2 + 1 = 120 characters, so the block with its two tags is at most 122
    # tokens, whatever the model does.
    params = SamplingParams(max_new_tokens=122, temperature=1.0, stop_token_ids=stops, grammar=g)
    out = model.generate(ctx, 8, params, torch.Generator().manual_seed(0))
    assert bool(out.finished.all())
    for row, n in zip(out.ids.tolist(), out.lengths.tolist()):
        text = tok.decode(row[:n])
        assert text.startswith(TRAJ_OPEN) and text.endswith(TRAJ_CLOSE), text
        p = parse_output(text)
        assert p.status == "ok" and p.exact, text
    assert out.logprobs[out.mask].isfinite().all()


def test_grpo_log_probs_of_a_constrained_rollout_are_the_samplers():
    # The rollout samples the grammar-masked policy; the engine must recompute exactly its log-probs (ratio 1 at
    # the start, the KL against a masked reference), not the unmasked policy's.
    from grpo_core.rollout import policy_logprobs

    model, tok = _model(1)
    g = _forced_block_grammar(tok)
    ids = encode_prompt(tok, [{"role": "user", "content": "plan the next three seconds"}], 0)
    ctx = model.prepare([VLMPrompt(ids, None), VLMPrompt(ids[:-2], None)])
    params = SamplingParams(max_new_tokens=122, temperature=0.9, stop_token_ids=stop_token_ids(tok), grammar=g)
    out = model.generate(ctx, 3, params, torch.Generator().manual_seed(0))
    states = g.states(out.ids)
    assert torch.equal(states[:, 0], torch.zeros(6, dtype=torch.long)) and bool((states[:, 1] > 0).all())
    prompt_index = torch.arange(2).repeat_interleave(3)
    with torch.no_grad():
        masked, _ = policy_logprobs(model, ctx, prompt_index, out.ids, out.mask, 0.9, 16, g.allowed, states)
        plain, _ = policy_logprobs(model, ctx, prompt_index, out.ids, out.mask, 0.9, 16)
    assert (masked[out.mask] - out.logprobs[out.mask]).abs().max().item() < 1e-5
    assert (plain[out.mask] - out.logprobs[out.mask]).abs().max().item() > 0.1  # the mask matters


def test_grammar_temperature_samples_the_block_cooler_and_its_log_probs_are_recomputed():
    # grammar_temperature: the block is drawn at its own temperature and the engine recomputes exactly those
    # log-probs. Near 0 every block token is the masked argmax (log-prob ~ 0); the free text keeps its temperature.
    from grpo_core.rollout import policy_logprobs

    model, tok = _model(1)
    g = tokenizer_grammar(tok)
    open_id = tok.token_id(TRAJ_OPEN)
    g.allowed[FREE] = False  # test only: free text of a few words, then the block (a random model rarely opens it)
    g.allowed[FREE, [open_id, 40, 41, 42, 43]] = True
    ids = encode_prompt(tok, [{"role": "user", "content": "plan the next three seconds"}], 0)
    ctx = model.prepare([VLMPrompt(ids, None), VLMPrompt(ids[:-2], None)])
    prompt_index = torch.arange(2).repeat_interleave(4)
    stops = stop_token_ids(tok)
    in_block = {}
    for block_t in (None, 0.5, 1e-4):
        params = SamplingParams(max_new_tokens=160, temperature=1.0, stop_token_ids=stops, grammar=g,
                                grammar_temperature=block_t)
        out = model.generate(ctx, 4, params, torch.Generator().manual_seed(3))
        states = g.states(out.ids)
        block = out.mask & (states != FREE)
        assert bool(out.finished.all()) and bool((out.mask & (states == FREE)).sum(1).gt(1).any())  # free text too
        with torch.no_grad():
            lp, _ = policy_logprobs(model, ctx, prompt_index, out.ids, out.mask, 1.0, 16, g.allowed, states, block_t)
        assert (lp[out.mask] - out.logprobs[out.mask]).abs().max().item() < 1e-4
        in_block[block_t] = out.logprobs[block].mean().item()
        if block_t is not None:
            with torch.no_grad():
                at_1, _ = policy_logprobs(model, ctx, prompt_index, out.ids, out.mask, 1.0, 16, g.allowed, states)
            free = out.mask & (states == FREE)
            assert torch.allclose(lp[free], at_1[free], atol=1e-5)  # free text at the plain temperature
            assert (lp[block] - at_1[block]).abs().max().item() > 1e-2
    assert in_block[1e-4] > -1e-3 > in_block[0.5] > in_block[None]  # cooler block, likelier tokens
    with pytest.raises(ValueError, match="needs a grammar"):
        model.generate(ctx, 1, SamplingParams(max_new_tokens=4, grammar_temperature=0.5))


def test_greedy_first_row_is_the_greedy_plan_under_the_grammar():
    model, tok = _model(1)
    g = tokenizer_grammar(tok)
    open_id = tok.token_id(TRAJ_OPEN)
    g.allowed[FREE] = False  # test only: the block first (a random model rarely opens it; greedy text loops)
    g.allowed[FREE, open_id] = True
    ids = encode_prompt(tok, [{"role": "user", "content": "plan the next three seconds"}], 0)
    ctx = model.prepare([VLMPrompt(ids, None), VLMPrompt(ids[:-2], None)])
    stops = stop_token_ids(tok)
    out = model.generate(ctx, 3, SamplingParams(max_new_tokens=160, temperature=1.0, stop_token_ids=stops,
                                                grammar=g, greedy_first=True), torch.Generator().manual_seed(3))
    greedy = model.generate(ctx, 1, SamplingParams(max_new_tokens=160, greedy=True, stop_token_ids=stops, grammar=g))
    assert bool(greedy.finished.all())
    for p in range(2):
        n = int(greedy.lengths[p])
        assert int(out.lengths[3 * p]) == n and torch.equal(out.ids[3 * p, :n], greedy.ids[p, :n]), p
        assert parse_output(tok.decode(out.ids[3 * p, :n].tolist(), skip_special_tokens=False)).points is not None
    assert not torch.equal(out.ids[1], out.ids[0])


def test_constrained_grpo_trains_and_every_rollout_parses():
    from grpo_core.config import GRPOConfig
    from grpo_core.dist import init_distributed
    from grpo_core.grpo import grpo_train

    model, tok = _model(2)
    g = _forced_block_grammar(tok)
    prompts = [VLMPrompt(encode_prompt(tok, [{"role": "user", "content": f"plan {i}"}], 0), None) for i in range(4)]
    seen = []

    def reward_fn(_prompts, comp, group_size):
        texts = tok.decode_batch([r[:n] for r, n in zip(comp.ids.tolist(), comp.lengths.tolist())])
        seen.extend(parse_output(t).status for t in texts)
        first_x = [float(parse_output(t).points[0, 0]) for t in texts]  # reward: a small first waypoint
        return [-abs(x) for x in first_x], {}

    cfg = GRPOConfig(steps=2, prompts_per_step=4, group_size=4, max_new_tokens=122, micro_batch_size=8, lr=1e-3,
                     beta=0.04, mu=1, temperature=1.0, stop_token_ids=list(stop_token_ids(tok)), progress=False,
                     warmup_steps=0)
    history = grpo_train(model.train(), prompts, reward_fn, cfg, init_distributed("cpu"), grammar=g)
    assert len(seen) == 32 and set(seen) == {"ok"}
    assert all(torch.isfinite(torch.tensor(h["train/loss"])) for h in history)
    # step 1 updates the policy once from where the reference is: the KL of the masked pair is exactly 0 (an
    # unmasked reference pass would put it at the mass the grammar removes); step 2 has moved
    assert history[0]["train/kl"] == 0.0 and history[1]["train/kl"] > 0.0
