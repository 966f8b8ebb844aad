"""Which steps `train-sft` runs, from which init, on which data, and which of them share the cores: both
`stage2_from` structures, recorded without training anything."""

import json
import time
from pathlib import Path

import pytest

from drive_r1.pipeline import Pipeline


def _plan(tmp_path, stage2_from: str, baselines: bool = True, vision: bool = False,
          seed: int = 0, overrides: tuple[str, ...] = ()) -> list[list[tuple[str, dict]]]:
    structure = [f"stage2_from={stage2_from}", f"baselines={str(baselines).lower()}",
                 f"vision_pretrain={str(vision).lower()}", f"seed={seed}"]
    p = Pipeline("micro", tmp_path, 1, structure + list(overrides))  # settings the step sets are checked against
    batches = []

    def record(jobs, distributed=True, **_):
        batch = []
        for name, args in jobs:
            sets = dict(args[i + 1].split("=", 1) for i, a in enumerate(args) if a == "--set")
            if args[:2] == ["data", "fast-slow"]:
                sets = {"model": args[args.index("--model") + 1]}
            batch.append((name, sets))
        batches.append(batch)

    p._run_parallel = record
    p.train_sft()
    return batches


def _init(sets: dict) -> str:
    return sets.get("model.init", "").split("/")[-2] if "model.init" in sets else ""


def test_paper_structure_starts_every_row_from_stage1(tmp_path):
    batches = _plan(tmp_path, "stage1")
    names = [[n for n, _ in b] for b in batches]
    assert names == [["stage1"], ["nocot", "cot_short"], ["fast-slow"], ["cot_mix", "cot_long"]]
    rows = {n: s for b in batches for n, s in b}
    assert {n: _init(rows[n]) for n in ("nocot", "cot_short", "cot_mix", "cot_long")} == dict.fromkeys(
        ("nocot", "cot_short", "cot_mix", "cot_long"), "stage1")
    assert rows["fast-slow"]["model"].endswith("nocot/model")  # the no-CoT row judges difficulty
    assert rows["cot_mix"]["data.train"].endswith("stage2/train.jsonl")
    assert rows["cot_long"]["data.train"].endswith("data/train.jsonl")
    assert (rows["cot_mix"]["target"], rows["cot_long"]["target"], rows["cot_short"]["target"]) == (
        "mix", "long", "short")


def test_probe_structure_continues_the_probe(tmp_path):
    batches = _plan(tmp_path, "probe")
    names = [[n for n, _ in b] for b in batches]
    # the fast-and-slow row first (GRPO waits on it in `demo`), then the longest rows
    assert names == [["stage1"], ["probe"], ["fast-slow"], ["cot_mix", "cot_long", "cot_short", "nocot"]]
    rows = {n: s for b in batches for n, s in b}
    assert _init(rows["probe"]) == "stage1" and rows["fast-slow"]["model"].endswith("probe/model")
    for n in ("nocot", "cot_mix", "cot_long", "cot_short"):
        assert _init(rows[n]) == "probe" and rows[n]["data.train"].endswith("stage2/train.jsonl")


@pytest.mark.parametrize("structure", ["probe", "stage1"])
def test_vision_pretrain_puts_stage0_first_and_freezes_the_vit_after_it(tmp_path, structure):
    batches = _plan(tmp_path, structure, vision=True)
    assert [n for n, _ in batches[0]] == ["stage0"] and [n for n, _ in batches[1]] == ["stage1"]
    rows = {n: s for b in batches for n, s in b}
    assert "model.init" not in rows["stage0"] and "model.freeze_vision" not in rows["stage0"]
    assert rows["stage0"]["data.val"].endswith("data/val.jsonl")
    assert _init(rows["stage1"]) == "stage0"
    trained = [n for n in rows if n not in ("stage0", "fast-slow")]
    assert len(trained) == (6 if structure == "probe" else 5)
    assert all(rows[n]["model.freeze_vision"] == "true" for n in trained)
    plain = {n: s for b in _plan(tmp_path, structure) for n, s in b}
    assert "stage0" not in plain and not any("model.freeze_vision" in s for s in plain.values())


def test_seed_reaches_every_training_step_and_not_the_world(tmp_path):
    rows = {n: s for b in _plan(tmp_path, "probe", vision=True, seed=3) for n, s in b}
    trained = [n for n in rows if n != "fast-slow"]
    assert len(trained) == 7
    assert all(rows[n]["train.seed"] == "3" and rows[n]["model.init_seed"] == "3" for n in trained)
    assert not any("data.seed" in s for s in rows.values())
    default = {n: s for b in _plan(tmp_path, "probe") for n, s in b}
    assert all(default[n]["train.seed"] == "0" for n in default if n != "fast-slow")


@pytest.mark.parametrize("vision, fresh", [(True, "stage0"), (False, "stage1")])
def test_model_preset_reaches_only_the_step_that_builds_the_fresh_model(tmp_path, vision, fresh):
    rows = {n: s for b in _plan(tmp_path, "probe", vision=vision, overrides=("model_preset=tiny-deep",))
            for n, s in b}
    assert [n for n, s in rows.items() if "model.preset" in s] == [fresh]
    assert rows[fresh]["model.preset"] == "tiny-deep" and "model.init" not in rows[fresh]
    default = {n: s for b in _plan(tmp_path, "probe", vision=vision) for n, s in b}
    assert not any("model.preset" in s for s in default.values())  # "": the step config's own preset
    mine = {n: s for b in _plan(tmp_path, "probe", vision=vision,
                                overrides=("model_preset=tiny-deep", f"{fresh}:model.preset=small")) for n, s in b}
    assert mine[fresh]["model.preset"] == "small"  # a step_set of the same key comes after, so it wins


def test_an_unknown_model_preset_is_named_before_anything_runs(tmp_path):
    with pytest.raises(SystemExit) as e:
        Pipeline("micro", tmp_path / "run", 1, ["model_preset=tiny-wide"])
    assert str(e.value) == ("pipeline: model_preset: unknown preset 'tiny-wide'; choose 'micro', 'tiny', "
                            "'tiny-deep' or 'small'")
    assert not (tmp_path / "run").exists()


def test_a_step_set_reaches_only_its_step_after_the_pipelines_own_sets(tmp_path):
    sets = ("stage0:train.steps=600", "stage0:vision_balance=0.5", "cot_mix:train.lr=1e-3", "cot_mix:train.seed=5")
    p = Pipeline("micro", tmp_path, 1, ["vision_pretrain=true", *sets])
    assert p.cfg.step_set == list(sets)  # what RUNS/pipeline.toml records
    rows = {n: s for b in _plan(tmp_path, "probe", vision=True, overrides=sets) for n, s in b}
    assert (rows["stage0"]["train.steps"], rows["stage0"]["vision_balance"]) == ("600", "0.5")
    assert rows["cot_mix"]["train.lr"] == "1e-3" and rows["cot_mix"]["train.seed"] == "5"  # the step's set wins
    others = [n for n in rows if n not in ("stage0", "cot_mix", "fast-slow")]
    assert len(others) == 5 and not any("train.steps" in rows[n] or "train.lr" in rows[n] for n in others)
    assert all(rows[n]["train.seed"] == "0" for n in others)


@pytest.mark.parametrize("setting, needle", [
    ("stage9:train.steps=1", "pipeline: step_set 'stage9:train.steps=1': this pipeline has no training step 'stage9'"),
    ("stage0:train.steps=1", "pipeline: step_set 'stage0:train.steps=1': this pipeline has no training step 'stage0'"),
    ("stage1:train.stepz=1", "pipeline: step_set for stage1: *configs/micro/stage1_qa.toml: unknown key 'train.stepz'"),
    ("grpo:train.steps=many", "pipeline: step_set for grpo: *configs/micro/grpo.toml: key 'train.steps': expected an "
                              "integer, got 'many'"),
])
def test_a_bad_step_set_is_named_before_anything_runs(tmp_path, setting, needle):
    with pytest.raises(SystemExit) as e:
        Pipeline("micro", tmp_path / "run", 1, ["vision_pretrain=false", setting])
    head, _, tail = needle.partition("*")
    assert str(e.value).startswith(head) and tail in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()


def test_without_baselines_only_the_fast_and_slow_row_follows(tmp_path):
    names = [[n for n, _ in b] for b in _plan(tmp_path, "stage1", baselines=False)]
    assert names == [["stage1"], ["nocot"], ["fast-slow"], ["cot_mix"]]


@pytest.mark.parametrize("constrain", [False, True])
def test_eval_constrain_reaches_every_planning_eval(tmp_path, monkeypatch, constrain):
    import drive_r1.results

    p = Pipeline("micro", tmp_path, 1)
    p.cfg.eval_constrain = constrain
    for name in ("nocot", "cot_mix", "grpo", "stage1"):
        (tmp_path / name / "model").mkdir(parents=True)
    jobs = []
    p._run_parallel = lambda batch, distributed=True, **_: jobs.extend(batch)
    monkeypatch.setattr(drive_r1.results, "results_table", lambda *a, **k: "table")
    p.eval()
    evals = {name: args for name, args in jobs if args[0] == "eval"}
    assert sorted(evals) == ["eval cot_mix", "eval grpo", "eval nocot"]
    assert all(("--constrain-trajectory" in args) == constrain for args in evals.values())
    assert all("--constrain-trajectory" not in args for name, args in jobs if args[0] == "eval-qa")


def test_unknown_structure_is_a_one_line_error(tmp_path):
    with pytest.raises(SystemExit, match="stage2_from = 'nope'"):
        _plan(tmp_path, "nope")


PRESETS = sorted(d.name for d in (Path(__file__).parent.parent / "configs").iterdir() if (d / "pipeline.toml").is_file())


def test_the_presets_are_found():
    assert {"micro", "tiny", "tiny-vision"} <= set(PRESETS)


@pytest.mark.parametrize("preset", PRESETS)
def test_every_preset_file_loads(preset):
    # A stale key in a preset would only fail minutes into `make demo`; load every file now.
    from drive_r1.config import load_config
    from drive_r1.recipes.grpo import GRPORecipe
    from drive_r1.recipes.sft import SFTRecipe

    p = Pipeline(preset, Path("unused"), 1)
    assert p.cfg.stage2_from in ("stage1", "probe")
    for name, cls in (("stage1_qa", SFTRecipe), ("nocot", SFTRecipe), ("stage2", SFTRecipe), ("grpo", GRPORecipe)):
        load_config(cls, p.configs / f"{name}.toml")
    assert load_config(SFTRecipe, p.configs / "stage0_vision.toml").stage == "vision"


def test_fsdp_shards_every_training_step_but_stage0(tmp_path):
    p = Pipeline("micro", tmp_path, 2, ["fsdp=true", "vision_pretrain=true"])
    args = {n: p._train_args(n, k, "stage1_qa.toml", [])[1] for n, k in (("stage0", "sft"), ("stage1", "sft"),
                                                                       ("grpo", "grpo"))}
    assert "train.fsdp=true" not in args["stage0"]
    assert "train.fsdp=true" in args["stage1"] and "train.fsdp=true" in args["grpo"]
    with pytest.raises(SystemExit, match="fsdp = true shards over ranks: run with NPROC=2 or more"):
        Pipeline("micro", tmp_path, 1, ["fsdp=true"])


def test_the_demo_says_first_when_it_will_run_in_fp32(monkeypatch):
    """`make demo` on a CPU without native bf16 says up front that it runs in fp32 and how long that took; with
    native bf16, another preset or another step it says nothing."""
    import torch

    import grpo_core.train_common as tc
    from drive_r1.pipeline import fp32_demo_note

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(tc, "bf16_native", lambda device_type: False)
    note = fp32_demo_note("demo", "tiny-vision")
    assert note is not None and "fp32" in note and "24-45 min" in note and "\n" not in note
    assert fp32_demo_note("eval", "tiny-vision") is None
    assert fp32_demo_note("demo", "micro") is None
    monkeypatch.setattr(tc, "bf16_native", lambda device_type: device_type == "cpu")
    assert fp32_demo_note("demo", "tiny-vision") is None


@pytest.mark.parametrize("setting, needle", [
    ("fresh_val=0", "pipeline: fresh_val must be >= 1 scene, got 0"),
    ("fresh_seed=-2", "pipeline: fresh_seed must be a world seed >= 0, or -1 for data.seed + 1; got -2"),
])
def test_an_eval_fresh_key_out_of_range_is_named_before_anything_runs(tmp_path, setting, needle):
    with pytest.raises(SystemExit) as e:
        Pipeline("micro", tmp_path / "run", 1, [setting])
    assert str(e.value) == needle and not (tmp_path / "run").exists()


def _sleepers(p, monkeypatch, log, seconds: dict[str, float], codes: dict[str, int] = {}):  # noqa: B006
    """Make each step `name` a process that logs its start and end to `log`, sleeps, and exits with codes[name]."""
    import sys

    def command(args, distributed):
        name = args[0]
        code = (f"import time; w = lambda e: open({str(log)!r}, 'a').write(e + ' {name}\\n'); w('start'); "
                f"time.sleep({seconds[name]}); w('end'); raise SystemExit({codes.get(name, 0)})")
        return [sys.executable, "-c", code]

    monkeypatch.setattr(p, "_command", command)


def test_side_by_side_steps_start_when_a_slot_and_their_inputs_are_free(tmp_path, monkeypatch):
    p = Pipeline("micro", tmp_path / "run", 1)
    p.parallel = 2
    log = tmp_path / "log"
    _sleepers(p, monkeypatch, log, {"a": 4.0, "c": 0.1, "b": 0.3, "d": 0.3})
    p._run_parallel([("a", ["a"]), ("c", ["c"]), ("b", ["b"]), ("d", ["d"])], after={"c": ("a", "x")}, label="all")
    # a and b take the two slots (c waits on a; x is outside the group: a step run before); when b ends d takes
    # its slot, and c starts only once a has ended
    events = log.read_text().split("\n")[:-1]
    assert set(events[:2]) == {"start a", "start b"}  # started together: either may write first
    assert events[2:] == ["end b", "start d", "end d", "end a", "start c", "end c"]
    timings = json.loads((tmp_path / "run" / "timings.json").read_text())
    assert set(timings) == {"a", "b", "c", "d", "all"} and timings["a"] >= 4.0 and timings["all"] >= timings["a"]


def test_a_failed_side_by_side_step_stops_its_neighbours(tmp_path, monkeypatch):
    p = Pipeline("micro", tmp_path / "run", 1)
    p.parallel = 2
    log = tmp_path / "log"
    _sleepers(p, monkeypatch, log, {"slow": 60.0, "bad": 0.2, "next": 0.1}, codes={"bad": 3})
    t0 = time.perf_counter()
    with pytest.raises(SystemExit, match="step 'bad' failed with exit code 3"):
        p._run_parallel([("slow", ["slow"]), ("bad", ["bad"]), ("next", ["next"])])
    assert time.perf_counter() - t0 < 30  # slow was killed, not waited for
    assert "start next" not in log.read_text() and "end slow" not in log.read_text()


def test_a_step_waiting_on_a_later_one_is_refused(tmp_path):
    p = Pipeline("micro", tmp_path / "run", 1)
    with pytest.raises(ValueError, match="step 'a' waits on"):
        p._run_parallel([("a", ["a"]), ("b", ["b"])], after={"a": ("b",)})


@pytest.mark.parametrize("structure", ["probe", "stage1"])
def test_demo_runs_grpo_and_the_evals_in_the_stage2_group(tmp_path, monkeypatch, structure):
    p = Pipeline("micro", tmp_path, 1, [f"stage2_from={structure}"])
    groups = []
    monkeypatch.setattr(p, "_run_parallel", lambda jobs, distributed=True, after=None, label="": groups.append(
        ([n for n, _ in jobs], after or {}, label)))
    monkeypatch.setattr(p, "_write_table", lambda *a: None)
    p.train_and_eval()
    names, after, label = groups[-1]
    evals = ["eval grpo", "eval nocot", "eval cot_long", "eval cot_short", "eval cot_mix", "eval-qa stage1"]
    rows = ["cot_mix", "grpo", "cot_long", "cot_short", "nocot"] if structure == "probe" else ["cot_mix", "grpo",
                                                                                               "cot_long"]
    assert names == rows + evals and label
    assert after["grpo"] == ("cot_mix",)  # GRPO waits on its start alone, not on the baselines
    assert all(after[f"eval {m}"] == (m,) for m in ("grpo", "nocot", "cot_long", "cot_short", "cot_mix"))
    assert "eval-qa stage1" not in after  # stage-1 was trained before the group
