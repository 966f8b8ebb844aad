"""What the SFT, GRPO and eval recipes share: config sections, turning planning samples into model prompts,
images, and building / loading / saving models.

This module is where `data`, `vlm` and `rewards` meet; `grpo_core` only ever sees `DrivePrompt` objects as opaque
prompts (the VLM reads their `input_ids` and `pixel_values`).
"""

from __future__ import annotations

import dataclasses
import json
import os
import tempfile
import threading
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import tomllib
import torch

from data.schema import PlanningSample, atomic_write_text, read_samples
from data.text import (
    MAX_WAYPOINT_DECIMALS,
    SYSTEM_PROMPT,
    SYSTEM_PROMPT_NO_COT,
    WAYPOINT_DECIMALS,
    format_user_prompt,
)
from drive_r1.config import ConfigError, load_config, to_toml
from grpo_core.checkpoint import latest_checkpoint
from grpo_core.policy import Completions
from vlm import VLM, Tokenizer, VLMPrompt, encode_prompt, load_pretrained, preset, save_pretrained
from vlm.grammar import TokenGrammar, trajectory_grammar
from vlm.image import MAX_TILES, image_dims, load_tiles, normalise, tile_budget, tile_count
from vlm.tokenizer import PAD, TRAJ_CLOSE, TRAJ_OPEN

SYSTEM_PROMPT_QA = "You are a driving assistant. Answer each numbered question about the camera images briefly."
IMAGE_MODES = ("real", "blank", "drop")
IMAGE_CACHE_BYTES = 4 << 30  # per process: what ImageStore keeps of the decoded images


@dataclass
class ModelSection:
    init: str = ""  # checkpoint directory to start from; "" = a fresh random model of `preset`
    preset: str = "tiny"  # vlm preset of a fresh model: micro | tiny | tiny-deep | small
    tokenizer: str = ""  # tokenizer.json for a fresh model; "" = train a byte-level BPE on the training text
    vocab_size: int = 1024  # BPE vocabulary size when a tokenizer is trained
    image_size: int = 0  # ViT input size of a fresh model; 0 = the preset's
    freeze_vision: bool = False  # keep the vision encoder (and its projector) fixed during training
    train_projector: bool = False  # with freeze_vision, still train the projector (mlp1), as InternVL's fine-tune
    # scripts do (freeze_backbone, not freeze_mlp)
    init_seed: int = 0  # seed of a fresh model's random weights
    waypoint_decimals: int = 0  # digits after the point in each waypoint read and written, saved; 0 = init's (fresh: 2)
    cv_plan: str = ""  # "yes" / "no": the planning prompt ends with the constant-velocity plan, saved; "" = init's (fresh: no)
    # RoPE positions of the answer's <trajectory> block: k >= 0 puts its <trajectory> token at the prompt's length
    # + k whatever the CoT before it, and the waypoints after it (0: where a no-CoT answer's are); -1: natural
    # positions, as released checkpoints run; saved with the model (VLMConfig.jump_position)
    trajectory_position: int = -2  # -2 = init's (fresh: -1); -1 = natural; k >= 0 = the prompt's length + k
    # InternVL's dynamic tiling: the ViT tiles a prompt's images share (each image max(1, max_tiles // n_images),
    # plus a thumbnail; VLMConfig.max_tiles), saved with the model; 0 = init's (fresh: 1, one tile an image; a
    # released InternVL directory: its config.json's max_dynamic_patch when dynamic_image_size, else 1)
    max_tiles: int = 0


@dataclass
class DataSection:
    train: str = ""  # planning samples JSONL to train on
    val: str = ""  # planning samples JSONL to evaluate on (stage 0's val accuracy; GRPO's train.eval_every check)
    limit: int = 0  # use only the first N samples of `train` (0 = all)

    def validate(self) -> None:
        if self.limit < 0:
            raise ValueError(f"config key 'limit' must be >= 0 (0 = all), got {self.limit}")


@dataclass
class DrivePrompt(VLMPrompt):
    """A VLM prompt that remembers its planning sample, so the reward function can score its completions. Without
    `pixel_values` it loads the sample's images from `store` when a batch needs them (`pixels`), so a dataset's
    prompts hold token ids, not images."""

    sample: PlanningSample | None = None
    store: ImageStore | None = None
    image_mode: str = "real"  # real | blank (IMAGE_MODES; "drop" prompts have no image tokens and no pixels)

    def pixels(self) -> torch.Tensor | None:
        if self.pixel_values is not None or self.store is None or self.sample is None:
            return self.pixel_values
        return self.store.pixels(self.sample, self.image_mode)

    def prefetch(self) -> None:
        """Start reading this prompt's images in the background (real images only: blank and dropped ones read
        no file)."""
        if self.pixel_values is None and self.store is not None and self.sample is not None \
                and self.image_mode == "real":
            self.store.prefetch(self.sample)


class ImageStore:
    """Loads each image as the model's ViT tiles (one, resized, unless `max_tiles` > 1: `vlm.image.tiles_rgb`) and
    keeps the most recently used ones, as uint8 RGB, up to `max_bytes` (IMAGE_CACHE_BYTES: every image of the
    built-in world at 112 px, 150 KB each as the model's float input, is 38 KB here; nuScenes at 448 px, 0.6 MB a
    tile, keeps about 7000 tiles and reads the rest again).

    `prefetch` reads a coming batch's images on a background thread (Pillow decodes and resizes without the GIL),
    so a training step's forward and backward hide the next step's reading; `pixels` waits for an image that is
    still being read, and raises its error (a missing or broken file) where it would have raised without it."""

    def __init__(self, size: int, max_bytes: int | None = None, max_tiles: int = 1, use_thumbnail: bool = True) -> None:
        if max_tiles < 1:
            raise ValueError(f"ImageStore: max_tiles must be at least 1, got {max_tiles}")
        self.size = size
        self.max_tiles = max_tiles
        self.use_thumbnail = use_thumbnail
        self.max_bytes = IMAGE_CACHE_BYTES if max_bytes is None else max_bytes
        self._cache: OrderedDict[tuple[Path, int], torch.Tensor] = OrderedDict()
        self._dims: dict[Path, tuple[int, int]] = {}
        self._lock = threading.Lock()  # guards _cache, bytes and _pending (the loader thread writes them)
        self._pending: dict[tuple[Path, int], Future] = {}
        self._loader: ThreadPoolExecutor | None = None  # started by the first prefetch
        self.bytes = 0  # held now

    @classmethod
    def for_model(cls, model: VLM, max_bytes: int | None = None) -> ImageStore:
        """The store that gives `model` its images as it was trained to see them (its size and tiling)."""
        return cls(image_size_of(model), max_bytes, model.cfg.max_tiles, model.cfg.use_thumbnail)

    def _budget(self, sample: PlanningSample) -> int:
        return tile_budget(self.max_tiles, len(sample.images))

    def tile_counts(self, sample: PlanningSample) -> list[int]:
        """ViT tiles per camera image of `sample`, in its order: 1 each without tiling; else from each file's size
        (read from its header once), as `pixels` will cut it."""
        if self.max_tiles == 1:
            return [1] * len(sample.images)
        budget = self._budget(sample)
        counts = []
        for p in sample.image_paths():
            if p not in self._dims:
                self._dims[p] = image_dims(p)
            counts.append(tile_count(*self._dims[p], budget, self.size, self.use_thumbnail))
        return counts

    def image_tokens(self, sample: PlanningSample, per_tile: int) -> list[int]:
        """The image-context tokens a prompt gives each of `sample`'s images (`per_tile` per ViT tile)."""
        return [per_tile * n for n in self.tile_counts(sample)]

    def _keep(self, key: tuple[Path, int], rgb: torch.Tensor) -> torch.Tensor:
        """Cache `rgb` as `key`'s (under the lock), evicting the least recently used past the budget."""
        if key in self._cache:  # read twice at once (a prefetch and a batch): keep one
            self._cache.move_to_end(key)
            return self._cache[key]
        self._cache[key] = rgb
        self.bytes += rgb.numel()
        while self.bytes > self.max_bytes and len(self._cache) > 1:
            _, old = self._cache.popitem(last=False)
            self.bytes -= old.numel()
        return rgb

    def _load(self, key: tuple[Path, int]) -> torch.Tensor:
        try:
            rgb = load_tiles(key[0], self.size, key[1], self.use_thumbnail)
            with self._lock:
                return self._keep(key, rgb)
        finally:
            with self._lock:
                self._pending.pop(key, None)

    def _tiles(self, path: Path, budget: int) -> torch.Tensor:
        key = (path, budget)
        with self._lock:
            rgb = self._cache.get(key)
            if rgb is not None:
                self._cache.move_to_end(key)
                return rgb
            pending = self._pending.get(key)
        if pending is not None:
            return pending.result()  # the loader's tensor, or its error raised here
        rgb = load_tiles(path, self.size, budget, self.use_thumbnail)
        with self._lock:
            return self._keep(key, rgb)

    def prefetch(self, sample: PlanningSample) -> None:
        """Start reading `sample`'s images in the background (those not cached or already being read)."""
        if not sample.images:
            return
        budget = self._budget(sample)
        with self._lock:
            if self._loader is None:
                self._loader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="image-prefetch")
            for p in sample.image_paths():
                key = (p, budget)
                if key not in self._cache and key not in self._pending:
                    self._pending[key] = self._loader.submit(self._load, key)

    def pixels(self, sample: PlanningSample, mode: str = "real") -> torch.Tensor | None:
        """[n_tiles, 3, S, S] normalised, every image's tiles in camera order (one tile a camera without tiling);
        `blank` gives the same shape with the ImageNet-mean colour (0 after normalisation) so only the visual
        information is removed; `drop` gives None (no image tokens)."""
        if mode not in IMAGE_MODES:
            raise ValueError(f"image mode {mode!r} is not one of {list(IMAGE_MODES)}")
        if mode == "drop" or not sample.images:
            return None
        if mode == "blank":
            return torch.zeros(sum(self.tile_counts(sample)), 3, self.size, self.size)
        budget = self._budget(sample)
        return normalise(torch.cat([self._tiles(p, budget) for p in sample.image_paths()]))


def plan_messages(sample: PlanningSample, cot: bool, with_images: bool, decimals: int = WAYPOINT_DECIMALS,
                  cv_plan: bool = False) -> list[dict]:
    user = format_user_prompt(sample, with_images=with_images, decimals=decimals, cv_plan=cv_plan)
    system = SYSTEM_PROMPT if cot else SYSTEM_PROMPT_NO_COT
    return [{"role": "system", "content": system}, {"role": "user", "content": user}]


def qa_messages(sample: PlanningSample) -> list[dict]:
    """All of a sample's domain questions in one user turn, numbered: the images are encoded once for all of them
    (a stage-1 step then teaches about 4x the answers of one-question prompts at the same cost)."""
    cams = "\n".join(f"{im['camera']}: <image>" for im in sample.images)
    questions = "\n".join(f"{i}. {qa['q']}" for i, qa in enumerate(sample.qa, 1))
    return [{"role": "system", "content": SYSTEM_PROMPT_QA}, {"role": "user", "content": f"{cams}\n{questions}"}]


def qa_answer_text(sample: PlanningSample) -> str:
    """The assistant turn for `qa_messages`: one numbered answer per line, in question order."""
    return "\n".join(f"{i}. {qa['a']}" for i, qa in enumerate(sample.qa, 1))


def split_qa_answers(text: str, n: int) -> list[str | None]:
    """The numbered answers of a generated QA turn: n entries, None where line 'k. ...' is missing."""
    out: list[str | None] = [None] * n
    for line in text.splitlines():
        head, sep, rest = line.partition(". ")
        if sep and head.strip().isdigit() and 1 <= int(head) <= n and out[int(head) - 1] is None:
            out[int(head) - 1] = rest.strip()
    return out


def plan_prompt(
    sample: PlanningSample, tok: Tokenizer, model: VLM, images: ImageStore, cot: bool, image_mode: str = "real"
) -> DrivePrompt:
    """The planning prompt of `sample`; its images are loaded from `images` when a batch needs them."""
    if image_mode not in IMAGE_MODES:
        raise ValueError(f"image mode {image_mode!r} is not one of {list(IMAGE_MODES)}")
    with_images = image_mode != "drop" and bool(sample.images)
    msgs = plan_messages(sample, cot, with_images=with_images, decimals=model.cfg.waypoint_decimals,
                         cv_plan=model.cfg.cv_plan_prompt)
    ids = encode_prompt(tok, msgs, images.image_tokens(sample, model.cfg.image_tokens_per_image) if with_images else 0)
    return DrivePrompt(ids, None, sample, images if with_images else None, image_mode)


def decode_completions(tok: Tokenizer, c: Completions) -> list[str]:
    """Each row's generated tokens as text, special tokens kept (the tags are what the format reward reads)."""
    ids = c.ids.tolist()
    lengths = c.lengths.tolist()
    return tok.decode_batch([row[:n] for row, n in zip(ids, lengths)], skip_special_tokens=False)


def completion_ids(tok: Tokenizer, text: str) -> list[int]:
    """SFT target ids: the assistant text, then the end of turn (<|im_end|> in chatml), as the template ends it."""
    return tok.encode(text) + [tok.end_of_turn_id]


def stop_token_ids(tok: Tokenizer) -> tuple[int, ...]:
    """Generation ends at </trajectory> (nothing may follow it) or at the end of turn / end-of-text."""
    return (tok.token_id(TRAJ_CLOSE), tok.end_of_turn_id, tok.token_id(PAD))


def fresh_model(section: ModelSection, tok: Tokenizer) -> VLM:
    cfg = preset(section.preset, vocab_size=tok.vocab_size, image_size=section.image_size or None)
    cfg.img_context_token_id = tok.img_context_id
    cfg.pad_token_id = tok.pad_id
    cfg.stop_token_ids = stop_token_ids(tok)
    gen = torch.Generator().manual_seed(section.init_seed)
    return VLM(cfg).init_weights(generator=gen)


def build_or_load(section: ModelSection, train_texts: Sequence[str]) -> tuple[VLM, Tokenizer]:
    """The model to train: `init` loaded from disk, or a fresh `preset` with a loaded or newly trained tokenizer.
    `train_texts` is read only to train a tokenizer (no `init`, no `tokenizer`). The section's text format keys
    (`waypoint_decimals`, `cv_plan`) override the init's when set; the model carries them into its checkpoint."""
    check_text_format(section)  # before any work
    if section.train_projector and not section.freeze_vision:
        raise ConfigError("config key 'model.train_projector': true needs model.freeze_vision = true (without it "
                          "the projector trains anyway)")
    if not section.init and not section.preset:
        raise ConfigError("config key 'model.init': empty, and model.preset is '' (this config trains no fresh "
                          "model): set model.init=DIR, the checkpoint to start from")
    if section.init:
        model, tok = load_pretrained(section.init)
    else:
        if section.tokenizer:
            tok = Tokenizer.from_file(section.tokenizer)
        else:
            tok = Tokenizer.train_bpe(train_texts, section.vocab_size)
        model = fresh_model(section, tok)
    if section.waypoint_decimals:
        model.cfg.waypoint_decimals = section.waypoint_decimals
    if section.cv_plan:
        model.cfg.cv_plan_prompt = section.cv_plan == "yes"
    if section.max_tiles:
        model.cfg.max_tiles = section.max_tiles
    if section.trajectory_position != -2:
        model.cfg.jump_position = section.trajectory_position
        model.cfg.jump_token_id = tok.token_id(TRAJ_OPEN) if section.trajectory_position >= 0 else -1
    if section.freeze_vision and model.vision_model is not None:
        model.vision_model.requires_grad_(False)
        model.mlp1.requires_grad_(section.train_projector)
    return model, tok


def check_text_format(section: ModelSection) -> None:
    """A ConfigError naming the key when `waypoint_decimals`, `trajectory_position`, `max_tiles` or `cv_plan` has a
    value it cannot take."""
    d = section.waypoint_decimals
    if not 0 <= d <= MAX_WAYPOINT_DECIMALS:
        raise ConfigError(f"config key 'model.waypoint_decimals': {d} is not 0 (the init's) "
                          f"or 1 to {MAX_WAYPOINT_DECIMALS}")
    if section.trajectory_position < -2:
        raise ConfigError(f"config key 'model.trajectory_position': {section.trajectory_position} is not -2 (the "
                          "init's), -1 (natural) or a position k >= 0")
    if not 0 <= section.max_tiles <= MAX_TILES:
        raise ConfigError(f"config key 'model.max_tiles': {section.max_tiles} is not 0 (the init's) or 1 to {MAX_TILES}")
    if section.cv_plan not in ("", "yes", "no"):
        raise ConfigError(f"config key 'model.cv_plan': {section.cv_plan!r} is not "
                          "\"yes\", \"no\" or \"\" (the init's)")


def tokenizer_corpus(samples: Sequence[PlanningSample], decimals: int = WAYPOINT_DECIMALS) -> list[str]:
    """Every text a model of this project reads or writes, for BPE training. The prompts include the
    constant-velocity line, so one tokenizer fits a prompt with or without it."""
    from data.text import format_target

    texts = [SYSTEM_PROMPT, SYSTEM_PROMPT_NO_COT, SYSTEM_PROMPT_QA]
    for s in samples:
        texts.append(format_user_prompt(s, decimals=decimals, cv_plan=True))
        texts.append(format_target(s, "none", decimals))
        texts += list(s.cot.values())
        texts += [qa_messages(s)[1]["content"], qa_answer_text(s)]
    return texts


def image_size_of(model: VLM) -> int:
    return model.cfg.vision.image_size if model.cfg.vision is not None else 0


def finish_run(env, model: VLM, tok: Tokenizer, out: str | Path, resolved_toml: str) -> None:
    """Rank 0 saves the run's model and config; every rank waits for it, then the process group goes. A sharded
    model (train.fsdp) is first gathered in full onto rank 0, which every rank takes part in."""
    from grpo_core.dist import barrier, shutdown
    from grpo_core.fsdp import full_state_dict, is_sharded

    state = full_state_dict(model) if is_sharded(model) else None
    if env.is_main:
        save_run_model(model, tok, out, resolved_toml, state)
    barrier(env, "save")
    shutdown()


RECIPE_RECORD = "recipe.toml"  # in train.out_dir: the recipe a run's checkpoints were trained with


def note_recipe(recipe, given_out_dir: str, env) -> None:
    """Rank 0 records the run's recipe beside its checkpoints (`train.out_dir/recipe.toml`). When the run resumes
    from a checkpoint and its recipe outside `[train]` (which the engine compares itself) differs from the recorded
    one, one warning on stdout names the keys: the checkpoint's weights and data position go on, whatever a
    changed `model.init`, `data.train` or `target` now says."""
    if not env.is_main:
        return
    out_dir = Path(recipe.train.out_dir)
    record, now = out_dir / RECIPE_RECORD, resolved_toml(recipe, given_out_dir)
    if recipe.train.resume and record.is_file() and latest_checkpoint(out_dir) is not None:
        try:
            before = _flat(tomllib.loads(record.read_text(encoding="utf-8")))
        except (tomllib.TOMLDecodeError, UnicodeDecodeError):
            before = {}
        after = _flat(tomllib.loads(now))
        changed = sorted(k for k in set(before) | set(after)
                         if not k.startswith("train.") and before.get(k) != after.get(k))
        if changed:
            print(f"warning: {out_dir} resumes with other settings than its checkpoints were trained with, in "
                  f"{changed}; the checkpoint's weights and data position go on", flush=True)
    atomic_write_text(record, now)


def _flat(table: dict, prefix: str = "") -> dict:
    """{"a.b": value} for every leaf of a nested TOML table."""
    out = {}
    for k, v in table.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def resolved_toml(recipe, given_out_dir: str) -> str:
    """The recipe config to save with the run: every key resolved, except `train.out_dir`, kept as the user gave it.
    Saved derived, it would point a copy of the config run with another `out` back at this run's checkpoints,
    which the copy would then resume and overwrite."""
    return to_toml(dataclasses.replace(recipe, train=dataclasses.replace(recipe.train, out_dir=given_out_dir)))


def save_run_model(model: VLM, tok: Tokenizer, out: str | Path, resolved_toml: str,
                   state: dict | None = None) -> Path:
    """model/ (checkpoint) and config.toml (the resolved recipe config) under the run directory `out`; `state`
    overrides the model's own weights (a sharded model's, gathered)."""
    out = Path(out)
    save_pretrained(model, tok, out / "model", state)
    from data.schema import atomic_write_text

    atomic_write_text(out / "config.toml", resolved_toml)
    return out / "model"


def parse_recipe_args(prog: str, description: str, cls: type, argv: list[str]):
    """`--config FILE.toml [--set key=value ...] [--help-config]` -> a resolved recipe config."""
    import argparse

    from drive_r1.config import describe

    ap = argparse.ArgumentParser(prog=prog, description=description)
    ap.add_argument("--config", help="TOML config file (see configs/)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    ap.add_argument("--help-config", action="store_true", help="list every config key with its default and meaning")
    args = ap.parse_args(argv)
    if args.help_config:
        print("\n".join(describe(cls)))
        raise SystemExit(0)
    return load_config(cls, args.config, args.set)


def model_and_samples(model_dir: str | Path, data: str | Path, limit: int = 0) -> list[PlanningSample]:
    """The checks the eval-like commands share: the model directory exists (a one-line error otherwise), and the
    samples JSONL reads with its images present, cut to the first `limit` samples when limit > 0."""
    if not Path(model_dir).is_dir():
        raise FileNotFoundError(f"{model_dir}: no such model directory")
    samples = read_samples(data, check_images=True)
    return samples[:limit] if limit else samples


def check_out_keeps_init(out: str, init: str) -> None:
    """A ConfigError naming 'out' when the run would save its model (OUT/model) over `init`, the checkpoint it
    starts from: a run never destroys its own input."""
    if init and Path(init).exists() and (Path(out) / "model").resolve() == Path(init).resolve():
        raise ConfigError(f"config key 'out': {out} would save the trained model over model.init {init}, the "
                          "model it starts from; choose another out")


def require(value: str, key: str) -> str:
    if not value:
        raise ConfigError(f"config key '{key}' must be set")
    return value


def write_json(path: str | Path, obj) -> None:
    from data.schema import atomic_write_text

    atomic_write_text(path, json.dumps(obj, indent=2) + "\n")


def rank_zero() -> bool:
    return int(os.environ.get("RANK", "0")) == 0


def tokenizer_grammar(tok: Tokenizer, decimals: int = WAYPOINT_DECIMALS) -> TokenGrammar:
    """The `<trajectory>` block's token automaton (`vlm.grammar`) for this tokenizer, numbers with `decimals` digits
    after the point. Both tags must be single tokens (they are added tokens in this project's tokenizers); otherwise a
    ValueError says which is not."""
    ids = {}
    for tag in (TRAJ_OPEN, TRAJ_CLOSE):
        try:
            ids[tag] = tok.token_id(tag)
        except KeyError:
            raise ValueError(f"the trajectory grammar needs {tag} as one token; this tokenizer splits it") from None
    pieces = tok.decode_batch([[i] for i in range(tok.vocab_size)])
    return trajectory_grammar(pieces, ids[TRAJ_OPEN], ids[TRAJ_CLOSE], stop_token_ids(tok), decimals=decimals)


__all__ = [
    "DataSection", "DrivePrompt", "ImageStore", "ModelSection", "build_or_load", "completion_ids", "decode_completions",
    "finish_run",
    "plan_prompt", "qa_messages", "qa_answer_text", "split_qa_answers", "plan_messages", "stop_token_ids",
    "save_run_model", "tokenizer_corpus", "parse_recipe_args", "tokenizer_grammar", "check_text_format",
]


# ---- command-line checks the recipes share: before a model loads ---------------------------------------


def _writable(directory: Path) -> str | None:
    """None when a file can be created in the existing `directory`, else why not (a probe file, removed)."""
    try:
        fd, probe = tempfile.mkstemp(dir=directory, prefix=".drive-r1-probe.")
    except OSError as e:
        return e.strerror or type(e).__name__
    os.close(fd)
    os.unlink(probe)
    return None


def _check_creatable(path: Path, flag: str) -> None:
    """The nearest existing ancestor of `path` is a directory this process can write in."""
    parent = path.parent
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent
    if not parent.is_dir():
        raise ValueError(f"{flag} {path}: {parent} is a file, not a directory")
    problem = _writable(parent)
    if problem:
        raise ValueError(f"{flag} {path}: cannot write in {parent} ({problem})")


def check_out_dir(path: str | Path, flag: str = "--out") -> None:
    """Fail early, naming `flag`, when output directory `path` cannot be created or written in."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise ValueError(f"{flag} {path}: is a file, not a directory")
        problem = _writable(path)
        if problem:
            raise ValueError(f"{flag} {path}: cannot write in it ({problem})")
        return
    _check_creatable(path, flag)


def check_out_file(path: str | Path, flag: str = "--out") -> None:
    """Fail early, naming `flag`, when output file `path` is a directory or cannot be created."""
    path = Path(path)
    if path.is_dir():
        raise ValueError(f"{flag} {path}: is a directory, not a file")
    _check_creatable(path, flag)
