"""bench.trl_race runs both engines end to end (at micro size: the race itself is `make bench`'s): the same
prompt ids reach TRL, every row of both engines runs to the full token count, and the result line names both."""

from __future__ import annotations

import json

from bench.trl_race import main, word_tokenizer


def test_the_word_tokenizer_gives_back_the_prompt_ids():
    tok = word_tokenizer(512)
    ids = [16, 17, 170, 511, 100]
    assert tok(" ".join(f"t{i}" for i in ids))["input_ids"] == ids  # 't17' is not read as 't1' + '7'


def test_the_race_runs_both_engines_to_the_full_length(capsys):
    assert main(["--preset", "micro", "--rounds", "1", "--steps", "1", "--new-tokens", "6", "--group", "3",
                 "--prompt-lens", "20,30"]) == 0
    result = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert result["preset"] == "micro" and result["batch"] == 6 and result["new_tokens"] == 6
    assert len(result["ours_runs"]) == 1 and len(result["trl_runs"]) == 1
    assert result["ours_step_s"] > 0 and result["trl_step_s"] > 0
