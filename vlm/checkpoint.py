"""Checkpoint directories: `config.json` + `model.safetensors` (or a sharded index) + `tokenizer.json` (or a
sentencepiece `tokenizer.model`, as InternLM2 ships it) + optionally `tokenizer_config.json`.

Four layouts load:
  * this project's (`"architecture": "DriveR1VLM"`), keys as in `VLM.state_dict()`;
  * an HF `Qwen2ForCausalLM` or `Phi3ForCausalLM` directory, as a text-only VLM (file keys gain the
    `language_model.` prefix);
  * a released InternVL2 `InternVLChatModel`, keys as-is, with the LM of InternVL2-1B (Qwen2), 2B (InternLM2) or
    4B (Phi-3).
The model is built on the meta device and the tensors are assigned with a strict key check. Nothing is pickled.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import sys
import tempfile
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import save_file

from .intern_vit import InternViTConfig
from .model import ARCHITECTURE, LM_CLASSES, VLM, VLMConfig
from .tokenizer import IMG_CONTEXT, INTERNVL_TEMPLATES, PAD, Tokenizer, umask

WEIGHTS, INDEX, CONFIG, TOKENIZER = "model.safetensors", "model.safetensors.index.json", "config.json", "tokenizer.json"
SPM_TOKENIZER, TOKENIZER_CONFIG = "tokenizer.model", "tokenizer_config.json"
# transformers' tokenizer classes that add a BOS token when tokenizer_config.json does not say (their add_bos_token
# default); every other class adds none.
BOS_BY_DEFAULT = ("LlamaTokenizer", "LlamaTokenizerFast", "InternLM2Tokenizer", "InternLM2TokenizerFast")


def read_config(path: Path) -> tuple[VLMConfig, str]:
    """config.json -> (config, key prefix to add to the file's tensor names). A file that is not a JSON object, or
    whose values have the wrong types, is a ValueError naming it."""
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no config.json")
    try:
        raw = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: not a JSON object")
    try:
        cfg, prefix = _config_from(raw, path)
        for part, name in ((cfg.lm, "lm"), (cfg.vision, "vision"), (cfg, "")):
            _check_types(part, name)
    except (TypeError, AttributeError, KeyError, IndexError) as e:
        what = f"missing key {e}" if isinstance(e, KeyError) else str(e)
        raise ValueError(f"{path}: not a valid checkpoint config ({what})") from None
    except ValueError as e:  # a config class's own check (heads that do not divide, a size it does not support)
        msg = str(e).removeprefix("config.json: ")
        raise ValueError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None
    return cfg, prefix



def _check_types(cfg: Any, where: str) -> None:
    """A TypeError naming the first field of config dataclass `cfg` whose value is not of its default's type (an
    int field may not hold a string or a bool; a float field takes an int). None: nothing to check."""
    if cfg is None:
        return
    for f in dataclasses.fields(cfg):
        default, value = f.default, getattr(cfg, f.name)
        if default is dataclasses.MISSING or default is None or dataclasses.is_dataclass(value):
            continue
        if isinstance(default, bool):
            ok = isinstance(value, bool)
        elif isinstance(default, int):
            ok = isinstance(value, int) and not isinstance(value, bool)
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        elif isinstance(default, (str, tuple)):
            ok = isinstance(value, type(default))
        else:
            ok = True
        name = f"{where + '.' if where else ''}{f.name}"
        if not ok:
            raise TypeError(f"{name} is {value!r}, not a {type(default).__name__}")
        if isinstance(default, float) and not math.isfinite(value):
            raise TypeError(f"{name} is {value!r}, not a finite number")


def _config_from(raw: dict, path: Path) -> tuple[VLMConfig, str]:
    arch = raw.get("architecture") or (raw.get("architectures") or [None])[0]
    if arch == ARCHITECTURE:
        return VLMConfig.from_dict(raw), ""
    if arch in ("Qwen2ForCausalLM", "Phi3ForCausalLM"):
        template = "phi3" if arch == "Phi3ForCausalLM" else "chatml"
        return VLMConfig(lm=LM_CLASSES[arch][0].from_hf(raw), chat_template=template), "language_model."
    if arch == "InternVLChatModel":
        llm = raw.get("llm_config", {})
        llm_arch = (llm.get("architectures") or [None])[0]
        if llm_arch not in LM_CLASSES:  # the LMs of InternVL2-1B, 2B and 4B
            raise ValueError(f"{path}: InternVL with LM {llm_arch!r} is not supported (only {', '.join(LM_CLASSES)})")
        if raw.get("ps_version", "v2") != "v2":
            raise ValueError(f"{path}: ps_version {raw['ps_version']!r} is not supported (only v2)")
        if raw.get("select_layer", -1) != -1:
            raise ValueError(f"{path}: select_layer {raw['select_layer']} is not supported (only -1)")
        template = raw.get("template", "Hermes-2")
        if template not in INTERNVL_TEMPLATES:
            raise ValueError(f"{path}: template {template!r} is not supported (only {', '.join(INTERNVL_TEMPLATES)})")
        if raw.get("dynamic_image_size", False) and raw.get("min_dynamic_patch", 1) != 1:
            raise ValueError(f"{path}: min_dynamic_patch {raw['min_dynamic_patch']} is not supported (only 1)")
        vision = InternViTConfig.from_internvl(raw.get("vision_config", {}))
        lm = LM_CLASSES[llm_arch][0].from_hf(llm)
        # InternVLChatConfig's defaults where the file is silent: no dynamic tiles, max_dynamic_patch 6, no thumbnail
        tiles = int(raw.get("max_dynamic_patch", 6)) if raw.get("dynamic_image_size", False) else 1
        return VLMConfig(lm=lm, vision=vision, chat_template=INTERNVL_TEMPLATES[template],
                         downsample_ratio=raw.get("downsample_ratio", 0.5), max_tiles=tiles,
                         use_thumbnail=bool(raw.get("use_thumbnail", False))), ""
    raise ValueError(
        f"{path}: unknown architecture {arch!r}; expected {ARCHITECTURE!r}, 'Qwen2ForCausalLM', 'Phi3ForCausalLM' or "
        "'InternVLChatModel'"
    )


def _read_tensors(d: Path) -> dict[str, torch.Tensor]:
    if (d / WEIGHTS).is_file():
        files = [d / WEIGHTS]
    elif (d / INDEX).is_file():  # sharded, as the hub publishes large checkpoints
        try:
            weight_map = json.loads((d / INDEX).read_text()).get("weight_map", {})
        except (json.JSONDecodeError, AttributeError) as e:
            raise ValueError(f"{d / INDEX}: not a safetensors index ({e})") from None
        files = [d / f for f in sorted(set(weight_map.values()))]
        for f in files:
            if not f.is_file():
                raise FileNotFoundError(f"{d / INDEX}: names {f.name}, which is missing")
    else:
        raise FileNotFoundError(f"{d}: no {WEIGHTS} (or {INDEX})")
    out: dict[str, torch.Tensor] = {}
    for f in files:
        out.update(read_safetensors(f))
    return out


def read_safetensors(f: Path) -> dict[str, torch.Tensor]:
    """Every tensor of one safetensors file; a file that is cut short, empty or not safetensors at all (what an
    interrupted copy leaves) is a ValueError naming it."""
    try:
        with safe_open(str(f), framework="pt") as fh:
            return {k: fh.get_tensor(k) for k in fh.keys()}
    except (SafetensorError, OSError) as e:
        raise ValueError(f"{f}: not a readable safetensors file ({e}); it may be cut short") from None


def _list_keys(keys: set[str], limit: int = 8) -> str:
    s = sorted(keys)
    return ", ".join(s[:limit]) + (f" ... (+{len(s) - limit} more)" if len(s) > limit else "")


def load_model(path: str | os.PathLike, dtype: torch.dtype = torch.float32, device: str | torch.device = "cpu") -> VLM:
    """Build on meta, read safetensors, assign with a strict key check (tied heads may be absent from the file)."""
    d = Path(path)
    if not d.is_dir():
        raise FileNotFoundError(f"{d}: no such checkpoint directory")
    cfg, prefix = read_config(d / CONFIG)
    with torch.device("meta"):
        model = VLM(cfg)
    state = {prefix + k: v for k, v in _read_tensors(d).items()}
    lm = model.language_model
    head, embed = f"language_model.{lm.head_key}", f"language_model.{lm.embed_key}"
    expected = set(model.state_dict().keys())
    if cfg.lm.tie_word_embeddings:
        expected.discard(head)
        state.pop(head, None)  # some writers store the tied copy too
    missing, unexpected = expected - state.keys(), state.keys() - expected
    if missing or unexpected:
        parts = []
        if missing:
            parts.append(f"missing tensors: {_list_keys(missing)}")
        if unexpected:
            parts.append(f"unexpected tensors: {_list_keys(unexpected)}")
        raise ValueError(f"{d}: weights do not match the config: " + "; ".join(parts))
    ref = model.state_dict()
    for k, v in state.items():
        if tuple(v.shape) != tuple(ref[k].shape):
            raise ValueError(f"{d}: tensor {k} has shape {tuple(v.shape)}, the config needs {tuple(ref[k].shape)}")
    state = {k: v.to(device=device, dtype=dtype) for k, v in state.items()}
    if cfg.lm.tie_word_embeddings:
        state[head] = state[embed]
    model.load_state_dict(state, strict=True, assign=True)
    model.language_model.tie_weights()  # assign=True replaced the shared Parameter by two; share one again
    return model


def _tokenizer_config(path: Path) -> tuple[dict[int, tuple[str, bool]], str | None]:
    """tokenizer_config.json -> (its added tokens {id: (content, special)}, the BOS token a conversation opens with
    or None). A missing file means neither."""
    if not path.is_file():
        return {}, None
    try:
        raw = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise ValueError(f"{path}: invalid JSON ({e})") from None
    if not isinstance(raw, dict):
        raise ValueError(f"{path}: not a JSON object")
    try:
        added = {int(i): (t["content"], bool(t.get("special", False)))
                 for i, t in (raw.get("added_tokens_decoder") or {}).items()}
    except (AttributeError, KeyError, TypeError, ValueError):
        raise ValueError(f"{path}: 'added_tokens_decoder' must map ids to {{\"content\": ...}} entries") from None
    bos = raw.get("bos_token")
    if isinstance(bos, dict):  # an AddedToken written out
        bos = bos.get("content")
    add = raw.get("add_bos_token", raw.get("tokenizer_class") in BOS_BY_DEFAULT)
    if add and not isinstance(bos, str):
        raise ValueError(f"{path}: add_bos_token is true but bos_token is {bos!r}")
    return added, (bos if add else None)


def load_tokenizer(d: Path, template: str = "chatml") -> Tokenizer:
    """The tokenizer of checkpoint directory `d`: tokenizer.json, or else a sentencepiece tokenizer.model (with
    tokenizer_config.json's added tokens); tokenizer_config.json's add_bos_token decides the BOS token."""
    added, bos = _tokenizer_config(d / TOKENIZER_CONFIG)
    try:
        if (d / TOKENIZER).is_file() or not (d / SPM_TOKENIZER).is_file():
            return Tokenizer.from_file(d / TOKENIZER, template, bos)
        return Tokenizer.from_sentencepiece(d / SPM_TOKENIZER, added, template, bos)
    except FileNotFoundError:
        raise FileNotFoundError(f"{d}: no {TOKENIZER} or {SPM_TOKENIZER}") from None
    except KeyError:
        raise ValueError(f"{d / TOKENIZER_CONFIG}: bos_token {bos!r} is not in the vocabulary") from None


def load_pretrained(path: str | os.PathLike, dtype: torch.dtype = torch.float32, device="cpu") -> tuple[VLM, Tokenizer]:
    """(model, tokenizer) from a checkpoint directory; fills the model's special-token ids from the tokenizer."""
    d = Path(path)
    model = load_model(d, dtype, device)
    cfg = model.cfg
    tok = load_tokenizer(d, cfg.chat_template)
    rows = cfg.lm.vocab_size
    if tok.vocab_size - len(tok.added) > rows:
        raise ValueError(f"{d}: the tokenizer has {tok.vocab_size - len(tok.added)} tokens but the model has {rows} "
                         "embeddings")
    if tok.vocab_size > rows:  # a released checkpoint without the project's special tokens (<think>, <trajectory>)
        new = [t for t in tok.added if tok.token_id(t) >= rows]
        model.language_model.grow_vocab(tok.vocab_size)
        print(f"{d}: added {len(new)} embedding rows, at the mean embedding, for {', '.join(new)}", file=sys.stderr)
    if cfg.img_context_token_id < 0:
        cfg.img_context_token_id = tok.token_id(IMG_CONTEXT)
    if not cfg.stop_token_ids:
        cfg.stop_token_ids = (tok.end_of_turn_id, tok.token_id(PAD))
    cfg.pad_token_id = tok.pad_id
    return model, tok


def _swap_in(tmp: Path, d: Path) -> None:
    """Rename the finished directory `tmp` to `d`. A `d` already there is first renamed aside, and only deleted
    once `tmp` is in its place: if a rename fails (a read-only directory, a full disk), `d` is left as it was and
    nothing stays behind but `tmp`, which the caller removes."""
    if not d.exists():
        os.replace(tmp, d)
        return
    old = Path(tempfile.mkdtemp(dir=d.parent, prefix=d.name + ".old-"))
    try:
        os.replace(d, old / d.name)
    except OSError:
        old.rmdir()
        raise
    try:
        os.replace(tmp, d)
    except OSError:
        os.replace(old / d.name, d)
        old.rmdir()
        raise
    shutil.rmtree(old, ignore_errors=True)
    if old.exists():
        print(f"{d}: saved; the previous checkpoint could not be deleted and is left at {old}", file=sys.stderr)


def save_pretrained(model: VLM, tok: Tokenizer, path: str | os.PathLike, state: dict | None = None) -> None:
    """Write config.json, model.safetensors, tokenizer.json and tokenizer_config.json into a temp dir, then rename
    it into place. `state` (default: model.state_dict()) gives the weights, e.g. a sharded model's gathered in
    full."""
    d = Path(path)
    d.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=d.parent, prefix=d.name + ".tmp-"))
    try:
        os.chmod(tmp, 0o777 & ~umask())  # mkdtemp makes it private; the renamed directory should not be
        state = dict(model.state_dict() if state is None else state)
        if model.cfg.lm.tie_word_embeddings:
            state.pop(f"language_model.{model.language_model.head_key}", None)  # safetensors refuses shared storage
        save_file({k: v.detach().contiguous().cpu() for k, v in state.items()}, str(tmp / WEIGHTS))
        config: dict[str, Any] = model.cfg.to_dict()
        (tmp / CONFIG).write_text(json.dumps(config, indent=2) + "\n")
        tok.save(tmp / TOKENIZER)
        # What load_tokenizer reads besides tokenizer.json: whether conversations open with a BOS token.
        bos = {"add_bos_token": tok.bos_id is not None, "bos_token": tok.bos_token}
        (tmp / TOKENIZER_CONFIG).write_text(json.dumps(bos, indent=2) + "\n")
        for f in tmp.iterdir():  # safetensors writes its file private
            os.chmod(f, 0o666 & ~umask())
        _swap_in(tmp, d)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)
