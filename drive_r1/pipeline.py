"""The Drive-R1 pipeline on the built-in world, step by step: what `make data`, `make train-sft`,
`make train-grpo`, `make eval` and `make demo` run.

    python -m drive_r1.pipeline STEP [--preset tiny-vision] [--runs runs/tiny-vision] [--nproc N] [--set key=value ...]

STEP is one of data, train-sft, train-grpo, eval, demo (all of them, then the results table and pictures), and
eval-fresh (the trained models on `fresh_val` scenes of another world seed, into RUNS/fresh/; not part of demo).
Training steps resume from the checkpoints they find under RUNS; `--fresh` deletes RUNS first (`make demo` does).
Every training and eval step is a `drive-r1` command run as a subprocess (under `torchrun --nproc_per_node N`
when N > 1) with the preset's TOML config from `configs/PRESET/`, so each step can also be run by hand: the
command lines are printed. Wall times per step go to RUNS/timings.json, the resolved pipeline config to
RUNS/pipeline.toml. `--set` overrides a pipeline.toml key (e.g. `--set stage2_from=stage1`), and `--set
STEP:KEY=VALUE` a key of one training step's config (e.g. `--set stage0:train.steps=600`; pipeline key step_set).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from drive_r1.config import ConfigError, load_config, to_toml

REPO = Path(__file__).resolve().parent.parent


@dataclass
class DataStep:
    train: int = 2000  # synthetic training samples
    val: int = 200  # synthetic validation samples
    seed: int = 0  # world seed
    image_size: int = 112  # rendered image size (px); the model's ViT input size


@dataclass
class PipelineConfig:
    data: DataStep = field(default_factory=DataStep)  # `make data`
    stage2_from: str = "probe"  # "stage1": every planning row starts from the stage-1 model, as in the paper (the
    # no-CoT row is the probe itself); "probe": the rows continue the no-CoT probe (more steps on numbers, but the
    # probe forgets what stage-1 taught about the images)
    vision_pretrain: bool = False  # stage 0 before stage-1 (not in the paper, which starts from pretrained
    # InternVL2): the fresh ViT learns the perception answers through per-token detectors (stage0_vision.toml);
    # stage-1 and every later step then keep the ViT frozen
    quantile: float = 0.5  # fast-and-slow: scenes whose no-CoT error is above this quantile get long CoT
    baselines: bool = True  # also train the long-only and short-only CoT models (the table's RP-CoT rows)
    eval_limit: int = 0  # evaluate on the first N val samples (0 = all)
    eval_batch_size: int = 50  # prompts per generation batch in eval
    eval_max_new_tokens: int = 256  # generation budget per val sample
    eval_constrain: bool = False  # decode every <trajectory> block under its grammar (`drive-r1 eval
    # --constrain-trajectory`): every row then parses and is scored on the same scenes; not the paper's decoding
    fast_slow_limit: int = 0  # score only the first N training scenes for the fast-and-slow split (0 = all)
    bf16: bool = True  # generate under bfloat16 autocast in fast-slow and eval (AMX CPUs: about 2x faster)
    parallel: int = 2  # independent single-process steps run side by side, one thread each (1 = one by one)
    viz_samples: int = 4  # sample pictures written by the demo
    fsdp: bool = False  # with NPROC >= 2, every SFT and GRPO step after stage 0 shards its model (train.fsdp)
    # The vlm preset of the fresh model that the first training step builds (stage 0 with vision_pretrain, else
    # stage-1), which every later step starts from: micro | tiny | tiny-deep | small; "" = that step config's
    # model.preset. A step_set of that step's model.preset; `--set model_preset=tiny-deep` is the model-size check
    model_preset: str = ""
    # "STEP:KEY=VALUE" overrides of one training step's config (STEP: stage0, stage1, probe, nocot, cot_mix,
    # cot_long, cot_short or grpo), after the pipeline's own; `--set stage0:train.steps=600` appends one
    step_set: list[str] = field(default_factory=list)
    seed: int = 0  # every training step's train.seed (data order, sampling) and the fresh model's model.init_seed;
    # the world (data.seed) stays, so runs with different seeds are scored on the same val scenes
    # `eval-fresh` (`make eval-fresh`): the trained models on val scenes of another world seed, which no setting was
    # chosen on (README, "On 1800 fresh val scenes"), into RUNS/fresh/ (data, eval, results.md)
    fresh_val: int = 1000  # fresh val scenes
    fresh_seed: int = -1  # their world seed; -1 = data.seed + 1


class Pipeline:
    def __init__(self, preset: str, runs: Path, nproc: int, overrides: list[str] = ()) -> None:
        self.preset, self.runs, self.nproc = preset, runs, nproc
        self.configs = REPO / "configs" / preset
        if not (self.configs / "pipeline.toml").is_file():
            known = sorted(p.name for p in (REPO / "configs").iterdir() if (p / "pipeline.toml").is_file())
            raise SystemExit(f"pipeline: no preset {preset!r} (configs/{preset}/pipeline.toml); known: {known}")
        steps = [o for o in overrides if ":" in o.split("=", 1)[0]]
        try:
            self.cfg = load_config(PipelineConfig, self.configs / "pipeline.toml",
                                   [o for o in overrides if o not in steps])
        except ConfigError as e:
            raise SystemExit(f"pipeline: {e}") from None
        self.cfg.step_set = list(self.cfg.step_set) + steps
        if self.cfg.model_preset:
            from vlm import preset

            try:
                preset(self.cfg.model_preset)
            except ValueError as e:
                raise SystemExit(f"pipeline: model_preset: {e}") from None
        self.step_sets = self._check_step_sets()
        self.parallel = max(1, self.cfg.parallel)
        if self.cfg.fsdp and nproc < 2:
            raise SystemExit("pipeline: fsdp = true shards over ranks: run with NPROC=2 or more")
        if self.cfg.fresh_val < 1:
            raise SystemExit(f"pipeline: fresh_val must be >= 1 scene, got {self.cfg.fresh_val}")
        if self.cfg.fresh_seed < -1:
            raise SystemExit(f"pipeline: fresh_seed must be a world seed >= 0, or -1 for data.seed + 1; got "
                             f"{self.cfg.fresh_seed}")
        self.timings_path = runs / "timings.json"
        self.timings = json.loads(self.timings_path.read_text()) if self.timings_path.is_file() else {}

    # ---- helpers -----------------------------------------------------------------------------------------------
    def _command(self, args: list[str], distributed: bool) -> list[str]:
        if distributed and self.nproc > 1:
            return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={self.nproc}",
                    "-m", "drive_r1.cli", *args]
        return [sys.executable, "-m", "drive_r1.cli", *args]

    def _run(self, name: str, args: list[str], distributed: bool = True) -> None:
        self._run_parallel([(name, args)], distributed)

    def _run_parallel(self, jobs: list[tuple[str, list[str]]], distributed: bool = True,
                      after: dict[str, tuple[str, ...]] | None = None, label: str = "") -> None:
        """Run independent steps side by side: single-process runs on this 2-core class of machine, where two
        one-thread processes do about 1.4x the work of one two-thread process. Up to `parallel` steps run at once,
        one thread each (the thread count does not change a step's numbers). A step starts as soon as a slot is
        free and the steps it waits on have finished (`after`: name -> step names; a name outside `jobs` is a
        step already run), the first such in list order: put the longest chain first. With NPROC > 1 (torchrun)
        the steps run one after another. timings.json gets each step's own wall time, and with more than one step
        the group's as `label` (default "A + B + ... (side by side)")."""
        names = [name for name, _ in jobs]
        after = {name: tuple(d for d in deps if d in names) for name, deps in (after or {}).items()}  # others ran
        for name, deps in after.items():
            if name not in names or any(names.index(d) >= names.index(name) for d in deps):
                raise ValueError(f"pipeline: step {name!r} waits on {deps}: each must come before it in the group")
        width = 1 if self.nproc > 1 or len(jobs) == 1 else self.parallel
        env = dict(os.environ)
        if width > 1:
            env["OMP_NUM_THREADS"] = "1"
        pending, running, done = list(jobs), {}, set()  # running: name -> (process, start time)
        t0 = time.perf_counter()
        try:
            while pending or running:
                for name, args in [j for j in pending if all(d in done for d in after.get(j[0], ()))]:
                    if len(running) == width:
                        break
                    print(f"\n== {name}: {' '.join(shlex.quote(c) for c in ['drive-r1', *args])}", flush=True)
                    running[name] = (subprocess.Popen(self._command(args, distributed), cwd=REPO, env=env),
                                     time.perf_counter())
                    pending.remove((name, args))
                finished = [n for n, (proc, _) in running.items() if proc.poll() is not None]
                if not finished:
                    time.sleep(0.2)
                    continue
                for name in finished:
                    proc, started = running.pop(name)
                    if proc.returncode != 0:
                        raise SystemExit(f"pipeline: step '{name}' failed with exit code {proc.returncode}")
                    done.add(name)
                    self.timings[name] = round(time.perf_counter() - started, 1)
                    self._save_timings()
        finally:
            for proc, _ in running.values():  # a failed step (or ^C) stops the ones beside it
                proc.kill()
                proc.wait()
        if len(jobs) > 1 and width > 1:
            self.timings[label or " + ".join(names) + " (side by side)"] = round(time.perf_counter() - t0, 1)
            self._save_timings()

    def _save_timings(self) -> None:
        from data.schema import atomic_write_text

        self.runs.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.timings_path, json.dumps(self.timings, indent=2) + "\n")

    def _step_config(self, name: str) -> str:
        """The configs/PRESET/ file a training step runs with."""
        files = {"stage0": "stage0_vision.toml", "stage1": "stage1_qa.toml", "probe": "nocot.toml",
                 "nocot": "nocot.toml" if self.cfg.stage2_from == "stage1" else "stage2.toml", "grpo": "grpo.toml"}
        return files.get(name, "stage2.toml")

    def _check_step_sets(self) -> dict[str, list[str]]:
        """`step_set` by step, each override checked against its step's config file before anything runs."""
        runs = {"stage1", "nocot", "cot_mix", "cot_long", "cot_short", "grpo"}
        runs |= {"stage0"} if self.cfg.vision_pretrain else set()
        runs |= {"probe"} if self.cfg.stage2_from == "probe" else set()
        out: dict[str, list[str]] = {}
        if self.cfg.model_preset:  # the step that builds the fresh model; the user's own step sets come after
            out["stage0" if self.cfg.vision_pretrain else "stage1"] = [f"model.preset={self.cfg.model_preset}"]
        for item in self.cfg.step_set:
            name, _, setting = item.partition(":")
            if name not in runs:
                raise SystemExit(f"pipeline: step_set {item!r}: this pipeline has no training step {name!r} "
                                 f"(it has {', '.join(sorted(runs))})")
            out.setdefault(name, []).append(setting)
        if out:
            from drive_r1.recipes.grpo import GRPORecipe
            from drive_r1.recipes.sft import SFTRecipe

            for name, sets in out.items():
                try:
                    load_config(GRPORecipe if name == "grpo" else SFTRecipe,
                                self.configs / self._step_config(name), sets)
                except ConfigError as e:
                    raise SystemExit(f"pipeline: step_set for {name}: {e}") from None  # e names the file
        return out

    @property
    def frozen(self) -> list[str]:
        """With vision_pretrain, every SFT step after stage 0 keeps its ViT fixed (GRPO configs freeze it anyway)."""
        return ["model.freeze_vision=true"] if self.cfg.vision_pretrain else []

    def _train_args(self, name: str, kind: str, config: str, sets: list[str]) -> tuple[str, list[str]]:
        args = ["train", kind, "--config", str(self.configs / config), "--set", f"out={self.runs / name}"]
        sets = [f"train.seed={self.cfg.seed}", f"model.init_seed={self.cfg.seed}"] + list(sets)
        if kind == "sft" and name != "stage0":
            sets = sets + self.frozen
        if self.cfg.fsdp and name != "stage0":  # stage 0 trains the ViT's detectors, which have no FSDP path
            sets = sets + ["train.fsdp=true"]
        sets = sets + self.step_sets.get(name, [])
        for s in sets:
            args += ["--set", s]
        return name, args

    def _train(self, name: str, kind: str, config: str, sets: list[str]) -> None:
        self._run(*self._train_args(name, kind, config, sets))

    @property
    def data_dir(self) -> Path:
        return self.runs / "data"

    def model(self, name: str) -> Path:
        return self.runs / name / "model"

    # ---- the steps ---------------------------------------------------------------------------------------------
    def data(self) -> None:
        d = self.cfg.data
        self._run("data", ["data", "synth", "--out", str(self.data_dir), "--train", str(d.train), "--val",
                           str(d.val), "--seed", str(d.seed), "--image-size", str(d.image_size)], distributed=False)

    def train_sft(self, then: list[tuple[str, list[str]]] = (), after: dict[str, tuple[str, ...]] | None = None,
                  label: str = "") -> None:
        """Stage-1 QA, the no-CoT probe (trajectory-only targets; it judges difficulty), the fast-and-slow split, and
        the stage-2 rows: fast-and-slow, and the long-only and short-only baselines. `then`: steps that join the
        last group of rows, the first of them right after the fast-and-slow row (`demo`: GRPO, then the evals, each
        waiting on its inputs by `after`); `label` names the group in timings.json.

        `stage2_from = "stage1"` (the paper): every planning row starts from the stage-1 model for the same steps and
        the probe is the no-CoT row. Rows that do not wait on each other run side by side: [no-CoT, short-only],
        the split, then [fast-and-slow, long-only].
        `stage2_from = "probe"`: every row, the no-CoT row included, continues the probe for stage2.toml's steps.
        """
        if self.cfg.stage2_from not in ("stage1", "probe"):
            raise SystemExit(f"pipeline: stage2_from = {self.cfg.stage2_from!r}; choose 'stage1' or 'probe'")
        train = self.data_dir / "train.jsonl"
        stage1 = [f"data.train={train}"]
        if self.cfg.vision_pretrain:
            self._train("stage0", "sft", "stage0_vision.toml", [f"data.train={train}",
                                                                 f"data.val={self.data_dir / 'val.jsonl'}"])
            stage1 += [f"model.init={self.model('stage0')}"]
        self._train("stage1", "sft", "stage1_qa.toml", stage1)
        paper = self.cfg.stage2_from == "stage1"
        init = f"model.init={self.model('stage1')}"
        probe = self._train_args("nocot" if paper else "probe", "sft", "nocot.toml", [f"data.train={train}", init])
        if paper:
            short = self._train_args("cot_short", "sft", "stage2.toml", [f"data.train={train}", init, "target=short"])
            self._run_parallel([probe, short] if self.cfg.baselines else [probe])
        else:
            self._run(*probe)
        stage2 = self.runs / "stage2" / "train.jsonl"
        self._run("fast-slow", ["data", "fast-slow", "--model", str(self.model(probe[0])), "--data", str(train),
                                "--out", str(stage2), "--quantile", str(self.cfg.quantile),
                                "--limit", str(self.cfg.fast_slow_limit)] + (["--bf16"] if self.cfg.bf16 else []))
        if not paper:
            init = f"model.init={self.model('probe')}"
        mix = self._train_args("cot_mix", "sft", "stage2.toml", [f"data.train={stage2}", init, "target=mix"])
        # the paper's rows see every training scene (set fast_slow_limit = 0); probe rows share the scored subset
        rows = f"data.train={train if paper else stage2}"
        long = self._train_args("cot_long", "sft", "stage2.toml", [rows, init, "target=long"])
        # the fast-and-slow row first: GRPO (a `then` step) waits on it alone, and the longest rows start first
        jobs = [mix, *then[:1], long] if self.cfg.baselines else [mix, *then[:1]]
        if not paper:
            nocot = self._train_args("nocot", "sft", "stage2.toml", [rows, init, "target=none"])
            short = self._train_args("cot_short", "sft", "stage2.toml", [rows, init, "target=short"])
            jobs = jobs + ([short] if self.cfg.baselines else []) + [nocot]
        self._run_parallel(jobs + list(then[1:]), after=after, label=label)

    def _grpo_job(self) -> tuple[str, list[str]]:
        return self._train_args("grpo", "grpo", "grpo.toml", [f"data.train={self.data_dir / 'train.jsonl'}",
                                                             f"data.val={self.data_dir / 'val.jsonl'}",
                                                             f"model.init={self.model('cot_mix')}"])

    def train_grpo(self) -> None:
        self._run(*self._grpo_job())

    def train_and_eval(self) -> None:
        """`demo`'s train-sft, train-grpo and eval. After the fast-and-slow split, the stage-2 rows, GRPO and the
        evals form one group (`_run_parallel`): GRPO starts as soon as the fast-and-slow row is trained and each
        eval as soon as its model is, beside the rows still training, so no core waits for a slower neighbour.
        Every step runs as `train-sft`, `train-grpo` and `eval` run it, with the same inputs and numbers."""
        if self.nproc > 1:  # torchrun steps run one after another anyway
            self.train_sft()
            self.train_grpo()
            self.eval()
            return
        grpo = self._grpo_job()
        models = self.planned_models()
        evals = self._eval_jobs(self.data_dir / "val.jsonl", self.runs / "eval", self.cfg.eval_limit,
                                names=["grpo", *[m for m in models if m != "grpo"]])
        after = {"grpo": ("cot_mix",)} | {job[0]: (job[0].split()[-1],) for job in evals if job[0].startswith("eval ")}
        self.train_sft(then=[grpo, *evals], after=after, label="stage-2 rows, grpo and evals (side by side)")
        self._write_table(self.runs, self.data_dir / "val.jsonl", self.cfg.eval_limit, self.timings)

    def planned_models(self) -> list[str]:
        """The planning models `train-sft` and `train-grpo` train under this config (results-table order)."""
        return ["nocot", *(["cot_long", "cot_short"] if self.cfg.baselines else []), "cot_mix", "grpo"]

    def models(self) -> list[str]:
        return [n for n in self.planned_models() if self.model(n).is_dir()]

    def _eval_jobs(self, val: Path, out: Path, limit: int, tag: str = "eval",
                   names: list[str] | None = None) -> list[tuple[str, list[str]]]:
        """One `drive-r1 eval --both` per trained model (or per one of `names`) on `val`, into out/<model>/, and
        eval-qa on stage-1."""
        jobs = []
        for name in self.models() if names is None else names:
            jobs.append((f"{tag} {name}", ["eval", "--model", str(self.model(name)), "--data", str(val), "--both",
                                           "--out", str(out / name), "--limit", str(limit),
                                           "--batch-size", str(self.cfg.eval_batch_size),
                                           "--max-new-tokens", str(self.cfg.eval_max_new_tokens)]
                         + (["--bf16"] if self.cfg.bf16 else [])
                         + (["--constrain-trajectory"] if self.cfg.eval_constrain else [])))
        if names is not None or self.model("stage1").is_dir():  # names: planned before stage-1 is trained
            jobs.append((f"{tag}-qa stage1", ["eval-qa", "--model", str(self.model("stage1")), "--data", str(val),
                                              "--out", str(out / "stage1_qa.json")]))
        return jobs

    def _write_table(self, root: Path, val: Path, limit: int, timings: dict | None) -> None:
        from data.schema import atomic_write_text
        from drive_r1.results import results_table

        table = results_table(root, val, limit, timings, train=self.data_dir / "train.jsonl")
        atomic_write_text(root / "results.md", table + "\n")
        print("\n" + table)

    def eval(self) -> None:
        self._run_parallel(self._eval_jobs(self.data_dir / "val.jsonl", self.runs / "eval", self.cfg.eval_limit))
        self._write_table(self.runs, self.data_dir / "val.jsonl", self.cfg.eval_limit, self.timings)

    def eval_fresh(self) -> None:
        """The trained models on `fresh_val` val scenes of world seed `fresh_seed` (data.seed + 1 by default): scenes
        that no preset setting was chosen on, as the 200 of `eval` were. RUNS/fresh/ holds their data, each model's
        predictions and scores, and results.md, the same table with its paired intervals."""
        if not self.models():
            raise SystemExit(f"pipeline: eval-fresh needs trained models in {self.runs}; run make train-sft first")
        d, fresh = self.cfg.data, self.runs / "fresh"
        seed = self.cfg.fresh_seed if self.cfg.fresh_seed >= 0 else d.seed + 1
        if seed == d.seed:
            raise SystemExit(f"pipeline: fresh_seed = {seed} is data.seed, whose val scenes eval already scores")
        val = fresh / "data" / "val.jsonl"
        self._run("fresh data", ["data", "synth", "--out", str(fresh / "data"), "--train", "0", "--val",
                                 str(self.cfg.fresh_val), "--seed", str(seed), "--image-size", str(d.image_size)],
                  distributed=False)
        self._run_parallel(self._eval_jobs(val, fresh / "eval", 0, tag="eval-fresh"))
        self._write_table(fresh, val, 0, None)

    def viz(self) -> None:
        preds = self.runs / "eval" / "grpo" / "predictions_image.jsonl"
        args = ["viz", "--data", str(self.data_dir / "val.jsonl"), "--out", str(self.runs / "pictures"),
                "--n", str(self.cfg.viz_samples)]
        if preds.is_file():
            args += ["--predictions", str(preds), "--metrics", str(self.runs / "grpo" / "train" / "metrics.jsonl")]
        self._run("viz", args, distributed=False)


STEPS = ("data", "train-sft", "train-grpo", "eval", "demo", "eval-fresh")


def fp32_demo_note(step: str, preset: str) -> str | None:
    """The line `demo` prints first when the default preset will run in fp32: no CUDA device (which the steps'
    `device = "auto"` would pick) and a CPU without native bf16 (`bf16_native`). None otherwise."""
    import torch

    from grpo_core.train_common import bf16_native

    if step != "demo" or preset != "tiny-vision" or torch.cuda.is_available() or bf16_native("cpu"):
        return None
    return ("pipeline: this CPU has no native bf16 (AMX-BF16 or AVX512-BF16), so every step runs in fp32: on 2 cores "
            "the demo took 24-45 min with a 300-step stage 0, against 17-20 on a CPU with AMX or AVX512-BF16 "
            "(README, 'A CPU without bf16')")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m drive_r1.pipeline", description=__doc__.split("\n\n")[0])
    ap.add_argument("step", choices=STEPS)
    ap.add_argument("--preset", default="tiny-vision",
                    help="configs/PRESET/ holds the step configs (default tiny-vision)")
    ap.add_argument("--runs", help="run directory (default runs/PRESET)")
    ap.add_argument("--nproc", type=int, default=int(os.environ.get("NPROC", "1")),
                    help="processes per step (torchrun) for training and eval (default 1)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                    help="override a key of configs/PRESET/pipeline.toml, e.g. --set stage2_from=stage1, or with "
                         "STEP: a key of one training step's config, e.g. --set stage0:train.steps=600 (repeatable)")
    ap.add_argument("--fresh", action="store_true",
                    help="delete the run directory first; otherwise each training step resumes from the checkpoint "
                         "it finds there, so a finished step is not redone even if its config changed")
    args = ap.parse_args(argv)
    runs = Path(args.runs or f"runs/{args.preset}")
    if args.fresh and runs.exists():
        marked = (runs / "timings.json").is_file() or (runs / "pipeline.toml").is_file()
        if not marked and any(runs.iterdir()):
            raise SystemExit(f"pipeline: --fresh refuses to delete {runs}: it holds files but no timings.json or "
                             "pipeline.toml, so it does not look like a pipeline run directory")
        print(f"pipeline: --fresh: deleting {runs}", flush=True)
        shutil.rmtree(runs)
    p = Pipeline(args.preset, runs, args.nproc, args.overrides)
    runs.mkdir(parents=True, exist_ok=True)
    from data.schema import atomic_write_text

    atomic_write_text(runs / "pipeline.toml", to_toml(p.cfg))
    note = fp32_demo_note(args.step, args.preset)
    if note:
        print(note, flush=True)
    t0 = time.perf_counter()
    if args.step in ("data", "demo"):
        p.data()
    if args.step == "train-sft":
        p.train_sft()
    if args.step == "train-grpo":
        p.train_grpo()
    if args.step == "eval":
        p.eval()
    if args.step == "demo":
        p.train_and_eval()
    if args.step == "eval-fresh":
        p.eval_fresh()
    if args.step == "demo":
        p.viz()
        total = time.perf_counter() - t0
        print(f"\ndemo finished in {total / 60:.1f} min; results in {p.runs / 'results.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
