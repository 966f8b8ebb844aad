"""Stage-1 QA packing: every question of a sample in one turn, answers numbered, and the parser of generated turns."""

from __future__ import annotations

from data.schema import read_samples
from drive_r1.recipes.common import qa_answer_text, qa_messages, split_qa_answers


def _sample(tmp_path):
    import subprocess
    import sys

    subprocess.run([sys.executable, "-m", "drive_r1.cli", "data", "synth", "--out", str(tmp_path), "--train", "3",
                    "--val", "1", "--image-size", "56", "--no-progress"], check=True, capture_output=True)
    return read_samples(tmp_path / "train.jsonl")[0]


def test_packed_prompt_numbers_every_question_and_answer(tmp_path):
    s = _sample(tmp_path)
    assert len(s.qa) >= 3
    user = qa_messages(s)[1]["content"]
    assert user.count("<image>") == len(s.images)
    for i, qa in enumerate(s.qa, 1):
        assert f"\n{i}. {qa['q']}" in user
    answers = qa_answer_text(s).split("\n")
    assert answers == [f"{i}. {qa['a']}" for i, qa in enumerate(s.qa, 1)]
    assert split_qa_answers(qa_answer_text(s), len(s.qa)) == [qa["a"] for qa in s.qa]


def test_split_answers_tolerates_missing_repeated_and_stray_lines():
    text = "2. It is red.\nnoise\n2. It is green.\n9. out of range\n 1. No, the lane is clear.<|im_end|>"
    assert split_qa_answers(text, 3) == ["No, the lane is clear.<|im_end|>", "It is red.", None]
    assert split_qa_answers("", 2) == [None, None]
