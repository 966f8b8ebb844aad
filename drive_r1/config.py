"""TOML configs loaded into dataclasses.

Every field is documented where it is declared: with `opt(default, "what it means")`, or with a trailing
`# comment` on its line (as `grpo_core` and `rewards` configs do); `describe(cls)` prints either. Loading is strict: an unknown key or a wrongly typed value raises `ConfigError`
naming the dotted key and the file. `--set a.b=value` overrides are parsed as TOML values (strings may be bare).
"""

from __future__ import annotations

import dataclasses
import inspect
import json
import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

T = TypeVar("T")


class ConfigError(ValueError):
    """A bad config file, key or value. The message names the key."""


def opt(default: Any, help: str) -> Any:
    """A documented dataclass field. Mutable defaults (lists, dataclasses) are copied per instance."""
    if dataclasses.is_dataclass(default) or isinstance(default, (list, dict)):
        return dataclasses.field(default_factory=lambda: _copy(default), metadata={"help": help})
    return dataclasses.field(default=default, metadata={"help": help})


def _copy(v: Any) -> Any:
    if dataclasses.is_dataclass(v):
        return dataclasses.replace(v)
    return json.loads(json.dumps(v))


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", str(tp))


def _coerce(value: Any, tp: Any, key: str) -> Any:
    """Check `value` against the annotation `tp`; ints are accepted for floats, lists for tuples."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _coerce(value, a, key)
            except ConfigError as e:
                errors.append(str(e))
        raise ConfigError(f"key '{key}': {value!r} does not fit {tp}")
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise ConfigError(f"key '{key}': {value!r} is not one of {list(typing.get_args(tp))}")
        return value
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"key '{key}': expected a list, got {value!r}")
        (elem,) = typing.get_args(tp)[:1] or (Any,)
        items = [_coerce(v, elem, f"{key}[{i}]") for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"key '{key}': expected a table, got {value!r}")
        return _build(tp, value, key + ".")
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"key '{key}': expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"key '{key}': expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"key '{key}': expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"key '{key}': expected a string, got {value!r}")
        return value
    raise ConfigError(f"key '{key}': unsupported type {_type_name(tp)}")


def _build(cls: type[T], table: dict, prefix: str = "", base: T | None = None) -> T:
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise ConfigError(f"unknown key '{prefix}{unknown[0]}' (known: {', '.join(sorted(names))})")
    obj = base if base is not None else cls()
    for k, v in table.items():
        cur = getattr(obj, k)
        if dataclasses.is_dataclass(hints[k]) and isinstance(v, dict):
            setattr(obj, k, _build(hints[k], v, f"{prefix}{k}.", cur))
        else:
            setattr(obj, k, _coerce(v, hints[k], prefix + k))
    # Re-run the dataclass's own checks on the final values (they ran on the defaults at construction).
    for hook in ("__post_init__", "validate"):
        if callable(getattr(obj, hook, None)):
            try:
                getattr(obj, hook)()
            except ValueError as e:
                raise ConfigError(f"[{prefix.rstrip('.') or 'top level'}] {e}") from None
    return obj


def _parse_override(text: str) -> tuple[list[str], Any]:
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected key=value")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw  # a bare string, e.g. --set data.train=runs/x/train.jsonl
    return key.split("."), value


def load_config(cls: type[T], path: str | Path | None = None, overrides: list[str] = ()) -> T:
    """Defaults <- TOML file <- `--set` overrides, with strict key and type checks."""
    table: dict = {}
    if path is not None:
        path = Path(path)
        if path.is_dir():
            raise ConfigError(f"{path}: is a directory, not a config file")
        if not path.is_file():
            raise ConfigError(f"{path}: no such config file")
        try:
            table = tomllib.loads(path.read_text(encoding="utf-8"))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{path}: not valid TOML ({e})") from None
        except UnicodeDecodeError:
            raise ConfigError(f"{path}: not UTF-8 text, so not a TOML config") from None
    for item in overrides:
        keys, value = _parse_override(item)
        node = table
        for k in keys[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {item!r}: '{k}' is not a table")
        node[keys[-1]] = value
    try:
        return _build(cls, table)
    except ConfigError as e:
        where = f"{path}: " if path is not None else ""
        raise ConfigError(f"{where}{e}") from None


def to_dict(cfg: Any) -> dict:
    return dataclasses.asdict(cfg)


def to_toml(cfg: Any) -> str:
    """The resolved config as TOML (saved next to every run)."""
    out: list[str] = []

    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, str):  # TOML's basic string: JSON's escapes, but no surrogate pairs (a path's emoji)
            return json.dumps(v, ensure_ascii=False)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        raise TypeError(type(v))

    def emit(d: dict, prefix: str) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and scalars:
            out.append(f"[{prefix}]")
        for k, v in scalars.items():
            if v is not None:
                out.append(f"{k} = {val(v)}")
        if scalars:
            out.append("")
        for k, v in tables.items():
            emit(v, f"{prefix}.{k}" if prefix else k)

    emit(to_dict(cfg), "")
    return "\n".join(out)


def _source_comments(cls: type) -> dict[str, str]:
    """{field: comment} read from the class source (and its dataclass bases): the field line's trailing comment,
    else the comment lines right above it."""
    out: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        try:
            src = inspect.getsource(klass)
        except (OSError, TypeError):
            continue
        above: list[str] = []
        for line in src.splitlines():
            if c := re.match(r"^\s+#\s?(.*)$", line):
                above.append(c.group(1).strip())
                continue
            if m := re.match(r"^\s+(\w+)\s*:[^#]*?(?:#\s*(.+))?$", line):
                doc = m.group(2) or " ".join(above)
                if doc:
                    out[m.group(1)] = doc.strip()
            above = []
    return out


def describe(cls: type, prefix: str = "") -> list[str]:
    """One line per key: dotted name, default and help. Used by `--help-config`."""
    lines = []
    hints = typing.get_type_hints(cls)
    comments = _source_comments(cls)
    inst = cls()
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        doc = f.metadata.get("help") or comments.get(f.name, "")
        if dataclasses.is_dataclass(tp):
            lines.append(f"[{prefix}{f.name}]  {doc}")
            lines += describe(tp, f"{prefix}{f.name}.")
        else:
            lines.append(f"  {prefix}{f.name} = {getattr(inst, f.name)!r}  # {doc}")
    return lines
