"""`VLMConfig.jump_position` (`model.trajectory_position`): a completion's <trajectory> token and everything after
it take RoPE positions from the prompt's length + k on, whatever the CoT before it. The sampler, the training
log-probs and a slow full-sequence forward with the positions written out by hand must agree."""

from __future__ import annotations

import pytest
import torch

from vlm import VLM, VLMPrompt, preset
from vlm.sampler import SamplingParams, left_padded_positions, position_jumps


def test_position_jumps_by_hand():
    ids = torch.tensor([[5, 7, 9, 1, 9], [9, 3, 4, 0, 0], [1, 2, 3, 4, 5]])
    assert position_jumps(ids, 9, 0).tolist() == [[0, 0, -2, -2, -2], [0, 0, 0, 0, 0], [0, 0, 0, 0, 0]]
    assert position_jumps(ids, 9, 10).tolist() == [[0, 0, 8, 8, 8], [10, 10, 10, 10, 10], [0, 0, 0, 0, 0]]


def _model(seed=0):
    cfg = preset("micro", text_only=True)
    return VLM(cfg).init_weights(generator=torch.Generator().manual_seed(seed)).eval()


def _slow_logprobs(model, prompt, completion, positions):
    """log p of each completion token from one full forward over prompt + completion at the given positions."""
    ids = torch.tensor([prompt + completion])
    lm = model.language_model
    valid = torch.ones_like(ids, dtype=torch.bool)
    h, _ = lm.model(lm.model.embed_tokens(ids), torch.tensor([positions]), valid)
    logp = lm.lm_head(h[0, len(prompt) - 1 : -1]).log_softmax(-1)
    return logp.gather(1, torch.tensor(completion)[:, None])[:, 0]


@pytest.mark.parametrize("k", [0, 7])
def test_sampler_training_and_a_full_forward_agree_on_the_jumped_positions(k):
    model = _model()
    prompt = [3, 17, 42, 8, 99, 23, 5]
    params = SamplingParams(max_new_tokens=12, greedy=True)
    with torch.no_grad():
        plain = model.generate(model.prepare([VLMPrompt(prompt)]), 1, params).ids[0].tolist()
    jump_at = 4
    model.cfg.jump_token_id, model.cfg.jump_position = plain[jump_at], k
    assert plain[jump_at] not in plain[:jump_at]  # the first occurrence is the one at index 4
    with torch.no_grad():
        out = model.generate(model.prepare([VLMPrompt(prompt)]), 1, params)
        done = out.ids[0].tolist()
        assert done[: jump_at + 1] == plain[: jump_at + 1]  # nothing moves before the jump token is fed
        p = len(prompt)
        positions = list(range(p)) + [p + t for t in range(jump_at)] + [p + k + t for t in range(len(done) - jump_at)]
        slow = _slow_logprobs(model, prompt, done, positions)
        ctx = model.prepare([VLMPrompt(prompt)])
        hidden = model.completion_hidden(ctx, torch.tensor([0]), out.ids, out.mask)
        train = model.language_model.lm_head(hidden[0]).log_softmax(-1).gather(1, out.ids[0][:, None])[:, 0]
    assert torch.allclose(out.logprobs[0], slow, atol=1e-5), (out.logprobs[0] - slow).abs().max()
    assert torch.allclose(train, slow, atol=1e-5), (train - slow).abs().max()
    natural = _slow_logprobs(model, prompt, done, list(range(p + len(done))))
    assert (natural - slow).abs().max() > 1e-3  # the positions matter: a natural-position forward disagrees


def test_a_no_cot_answer_is_unchanged_at_k_0():
    """With k = 0, an answer that opens with the jump token (a no-CoT answer's <trajectory>) keeps its positions."""
    model = _model(1)
    prompt = [4, 9, 13]
    params = SamplingParams(max_new_tokens=8, greedy=True)
    with torch.no_grad():
        plain = model.generate(model.prepare([VLMPrompt(prompt)]), 1, params)
        model.cfg.jump_token_id, model.cfg.jump_position = int(plain.ids[0, 0]), 0
        again = model.generate(model.prepare([VLMPrompt(prompt)]), 1, params)
    assert torch.equal(plain.ids, again.ids) and torch.allclose(plain.logprobs, again.logprobs, atol=0)


def test_the_setting_travels_with_the_checkpoint_and_the_recipe_sets_the_trajectory_token(tmp_path):
    from data.text import TRAJ_OPEN
    from drive_r1.config import ConfigError
    from drive_r1.recipes.common import ModelSection, build_or_load, save_run_model
    from vlm import load_pretrained

    texts = ["<trajectory>[(1.00, 2.00)]</trajectory> the road ahead is clear"] * 20
    model, tok = build_or_load(ModelSection(preset="micro", vocab_size=300, trajectory_position=0), texts)
    assert (model.cfg.jump_token_id, model.cfg.jump_position) == (tok.token_id(TRAJ_OPEN), 0)
    save_run_model(model, tok, tmp_path / "run", "")
    loaded, _ = load_pretrained(tmp_path / "run" / "model")
    assert loaded.position_jump == (tok.token_id(TRAJ_OPEN), 0)
    again, _ = build_or_load(ModelSection(init=str(tmp_path / "run" / "model")), [])  # -2: the init's
    assert again.position_jump == (tok.token_id(TRAJ_OPEN), 0)
    off, _ = build_or_load(ModelSection(init=str(tmp_path / "run" / "model"), trajectory_position=-1), [])
    assert off.position_jump is None
    with pytest.raises(ConfigError, match="'model.trajectory_position': -3"):
        build_or_load(ModelSection(preset="micro", trajectory_position=-3), texts)


def test_a_jump_past_the_context_is_refused():
    model = _model()
    model.cfg.jump_token_id, model.cfg.jump_position = 5, 1000  # micro: 1024 positions
    with pytest.raises(ValueError, match="jump position 1000 .model.trajectory_position. \\+ max_new_tokens 30"):
        model.generate(model.prepare([VLMPrompt([1, 2, 3])]), 1, SamplingParams(max_new_tokens=30, greedy=True))


@pytest.mark.parametrize("k", [0, 7])
def test_a_full_sequence_forward_takes_the_jumped_positions_given_the_prompt_lengths(k):
    """`VLM.forward` on padded whole sequences (left padding, then right padding) puts each row's first jump token
    after its prompt where the sampler does: its log-probs equal `completion_hidden`'s, row by row. A jump-token
    id inside the prompt does not move anything, nor does a completion without one."""
    model = _model(2)
    jump = 11
    model.cfg.jump_token_id, model.cfg.jump_position = jump, k
    rows = [  # (prompt, completion)
        ([3, 17, jump, 8, 99], [5, 6, jump, 40, 41, 42]),  # the prompt's own jump id stays put
        ([4, 9], [jump, 30, 31]),  # opens with it (a no-CoT answer)
        ([7, 8, 9, 10, 12, 13], [50, 51]),  # none
    ]
    width = max(len(p) for p, _ in rows) + max(len(c) for _, c in rows) + 1
    ids = torch.zeros((len(rows), width), dtype=torch.long)
    valid = torch.zeros_like(ids, dtype=torch.bool)
    lead = [2, 0, 1]  # left pads per row; the rest of the row after the sequence is right padding
    for i, (p, c) in enumerate(rows):
        seq = p + c
        ids[i, lead[i] : lead[i] + len(seq)] = torch.tensor(seq)
        valid[i, lead[i] : lead[i] + len(seq)] = True
    with torch.no_grad():
        logp = model(ids, valid.long(), prompt_lengths=torch.tensor([len(p) for p, _ in rows])).log_softmax(-1)
        for i, (p, c) in enumerate(rows):
            at = lead[i] + len(p) - 1  # the logits that predict completion token 0
            full = logp[i, at : at + len(c)].gather(1, torch.tensor(c)[:, None])[:, 0]
            ctx = model.prepare([VLMPrompt(p)])
            cid = torch.tensor([c])
            hidden = model.completion_hidden(ctx, torch.tensor([0]), cid, torch.ones_like(cid, dtype=torch.bool))
            ref = model.language_model.lm_head(hidden[0]).log_softmax(-1).gather(1, cid[0][:, None])[:, 0]
            assert torch.allclose(full, ref, atol=1e-5), (i, (full - ref).abs().max())
        h, _ = model.language_model.model(model.embed(ids, valid, None), left_padded_positions(valid), valid)
        natural = model.language_model.lm_head(h).log_softmax(-1)
    assert (natural[0] - logp[0])[valid[0]].abs().max() > 1e-3  # row 0's jump moves its tail


def test_a_full_sequence_forward_of_a_jump_model_needs_the_prompt_lengths():
    model = _model()
    model.cfg.jump_token_id, model.cfg.jump_position = 5, 0
    with pytest.raises(ValueError, match="trajectory_position = 0.*needs prompt_lengths"):
        model(torch.tensor([[1, 2, 5, 3]]))
