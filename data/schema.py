"""The planning-sample schema shared by the world, the converters, the recipes and `drive-r1 score`.

One sample per keyframe, one JSON object per line. Images are files referenced by a path relative to the JSONL
file. Frame: the ego frame at the current time, x forward, y left, metres; yaw counter-clockwise from x.
Timing: 0.5 s per step; 4 history points at -2.0 ... -0.5 s (oldest first) and 6 future points at 0.5 ... 3.0 s.

A reader validates every line; a bad record raises `DataError` naming the file, the line and the field.
Writers write to a temporary file and rename it, so a crash never leaves a half-written dataset.
"""

from __future__ import annotations

import functools
import json
import math
import os
import tempfile
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Iterable, Iterator

N_HISTORY = 4
N_FUTURE = 6
DT = 0.5
COMMANDS = ("LEFT", "RIGHT", "FORWARD")
LATERAL = ("straight", "left turn", "right turn", "left lane change", "right lane change")
LONGITUDINAL = ("accelerate", "keep speed", "decelerate", "stop")
VEHICLE_CATEGORIES = ("car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle", "bicycle")
HUMAN_CATEGORIES = ("pedestrian",)
QA_DOMAINS = ("traffic knowledge", "element recognition", "traffic graph", "target attributes", "ego decision")
COT_MODES = ("none", "short", "long")


class DataError(ValueError):
    """A bad dataset file or record. The message names the file, the line and the field."""


@dataclass
class Agent:
    id: str
    category: str
    size: list[float]  # [length, width] in metres
    pose: list[float]  # [x, y, yaw] now, in the ego frame
    future: list[list[float] | None]  # 6 x ([x, y, yaw] or None when unknown)


@dataclass
class PlanningSample:
    id: str
    scene: str
    images: list[dict[str, str]]  # [{camera, path}], path relative to the JSONL file
    ego_history: list[list[float]]  # 4 x [x, y], oldest first
    ego_status: dict[str, float]  # {speed m/s, accel m/s^2, yaw_rate rad/s}
    command: str  # LEFT | RIGHT | FORWARD
    future: list[list[float]]  # 6 x [x, y]
    future_mask: list[int]  # 6 x 0/1
    meta_action: dict[str, str]  # {lateral, longitudinal}
    agents: list[Agent] = field(default_factory=list)
    qa: list[dict[str, str]] = field(default_factory=list)  # [{domain, q, a}]
    cot: dict[str, str] = field(default_factory=dict)  # {short, long}
    cot_mode: str | None = None
    # Not serialised: the directory image paths are relative to (set by the reader).
    root: str = field(default="", repr=False, compare=False)

    def image_paths(self) -> list[Path]:
        return [Path(self.root) / im["path"] for im in self.images]

    def to_json(self) -> dict[str, Any]:
        """A JSON-ready dict. Nested lists are shared with the sample, not copied (dataclasses.asdict's deep
        copy was a tenth of `drive-r1 data synth`'s time): copy before mutating it."""
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "root"}
        d["agents"] = [dict(vars(a)) for a in self.agents]
        if d["cot_mode"] is None:
            d.pop("cot_mode")
        return d


def relocate(sample: PlanningSample, out_dir: str | os.PathLike) -> PlanningSample:
    """The same sample with its image paths relative to `out_dir`, for writing it into a JSONL file there."""
    images = [{**im, "path": os.path.relpath(p.resolve(), Path(out_dir).resolve())}
              for im, p in zip(sample.images, sample.image_paths())]
    return PlanningSample(**{**sample.__dict__, "images": images, "root": str(out_dir)})


def _fail(where: str, field_name: str, msg: str) -> DataError:
    return DataError(f"{where}: field '{field_name}': {msg}")


def is_finite_number(v: Any) -> bool:
    """An int or float (not a bool) that is finite as a float: an int too large for a float (a 400-digit number)
    is not, where math.isfinite would raise OverflowError."""
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _num(v: Any, where: str, name: str) -> float:
    if not is_finite_number(v):
        raise _fail(where, name, f"expected a finite number, got {_short(v)}")
    return float(v)


def _short(v: Any, n: int = 80) -> str:
    """repr(v) cut to n characters, so a 400-digit number or a huge list does not flood the one-line error."""
    if isinstance(v, int) and v.bit_length() > 1024:
        return "an integer too large for a float"
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _is_vector(p: Any, dim: int) -> bool:
    """A list of `dim` finite numbers (bools excluded). The fast path: most records are valid, and a reader of
    6,019 samples x 20 agents checks 800k points. An int too large for a float is not a vector (the slow path
    then names it)."""
    try:
        return type(p) is list and len(p) == dim and all(
            (type(c) is float or type(c) is int) and math.isfinite(c) for c in p
        )
    except OverflowError:
        return False


def _points(v: Any, n: int, dim: int, where: str, name: str) -> list[list[float]]:
    if not isinstance(v, list) or len(v) != n:
        got = len(v) if isinstance(v, list) else type(v).__name__
        raise _fail(where, name, f"expected {n} points, got {got}")
    out = []
    for i, p in enumerate(v):
        if _is_vector(p, dim):
            out.append([float(c) for c in p])
            continue
        if not isinstance(p, list) or len(p) != dim:
            raise _fail(where, f"{name}[{i}]", f"expected {dim} numbers, got {_short(p)}")
        out.append([_num(c, where, f"{name}[{i}]") for c in p])
    return out


def _size(v: Any, where: str, name: str) -> list[float]:
    """An agent box [length, width]: two finite numbers, both > 0 (a box of no or negative extent hits nothing)."""
    size = _points([v], 1, 2, where, name)[0]
    if not (size[0] > 0 and size[1] > 0):
        raise _fail(where, name, f"expected [length, width] > 0 metres, got {_short(v)}")
    return size


def _str(v: Any, where: str, name: str, choices: Iterable[str] | None = None) -> str:
    if not isinstance(v, str):
        raise _fail(where, name, f"expected a string, got {v!r}")
    if choices is not None and v not in choices:
        raise _fail(where, name, f"{v!r} is not one of {list(choices)}")
    return v


def _require(obj: dict, key: str, where: str, parent: str = "") -> Any:
    """obj[key], or a DataError naming the dotted field (e.g. 'ego_status.yaw_rate') when it is absent."""
    if key not in obj:
        raise _fail(where, f"{parent}.{key}" if parent else key, "missing")
    return obj[key]


def sample_from_json(obj: Any, where: str, root: str = "") -> PlanningSample:
    """Validate one decoded JSON record. `where` is e.g. 'val.jsonl:12' and prefixes every error."""
    if not isinstance(obj, dict):
        raise DataError(f"{where}: expected a JSON object, got {type(obj).__name__}")
    sid = _str(_require(obj, "id", where), where, "id")
    scene = _str(_require(obj, "scene", where), where, "scene")
    images = _require(obj, "images", where)
    if not isinstance(images, list):
        raise _fail(where, "images", "expected a list")
    for i, im in enumerate(images):
        if not isinstance(im, dict) or not isinstance(im.get("camera"), str) or not isinstance(im.get("path"), str):
            raise _fail(where, f"images[{i}]", f"expected {{camera, path}} strings, got {im!r}")
    history = _points(_require(obj, "ego_history", where), N_HISTORY, 2, where, "ego_history")
    status = _require(obj, "ego_status", where)
    if not isinstance(status, dict):
        raise _fail(where, "ego_status", "expected an object")
    status = {k: _num(_require(status, k, where, "ego_status"), where, f"ego_status.{k}")
              for k in ("speed", "accel", "yaw_rate")}
    command = _str(_require(obj, "command", where), where, "command", COMMANDS)
    future = _points(_require(obj, "future", where), N_FUTURE, 2, where, "future")
    mask = _require(obj, "future_mask", where)
    if not isinstance(mask, list) or len(mask) != N_FUTURE or any(m not in (0, 1) or isinstance(m, float) for m in mask):
        raise _fail(where, "future_mask", f"expected {N_FUTURE} values of 0 or 1, got {mask!r}")
    meta = _require(obj, "meta_action", where)
    if not isinstance(meta, dict):
        raise _fail(where, "meta_action", "expected an object")
    meta = {
        "lateral": _str(_require(meta, "lateral", where, "meta_action"), where, "meta_action.lateral", LATERAL),
        "longitudinal": _str(_require(meta, "longitudinal", where, "meta_action"), where, "meta_action.longitudinal", LONGITUDINAL),
    }
    agents = []
    for i, a in enumerate(obj.get("agents", [])):
        w = f"agents[{i}]"
        if not isinstance(a, dict):
            raise _fail(where, w, "expected an object")
        fut = _require(a, "future", where, w)
        if not isinstance(fut, list) or len(fut) != N_FUTURE:
            raise _fail(where, f"{w}.future", f"expected {N_FUTURE} entries")
        fut_ok = [
            None if p is None else [float(c) for c in p] if _is_vector(p, 3) else _points([p], 1, 3, where, f"{w}.future")[0]
            for p in fut
        ]
        agents.append(
            Agent(
                id=str(_require(a, "id", where, w)),
                category=_str(_require(a, "category", where, w), where, f"{w}.category"),
                size=_size(_require(a, "size", where, w), where, f"{w}.size"),
                pose=_points([_require(a, "pose", where, w)], 1, 3, where, f"{w}.pose")[0],
                future=fut_ok,
            )
        )
    qa = obj.get("qa", [])
    if not isinstance(qa, list) or any(
        not isinstance(x, dict) or not all(isinstance(x.get(k), str) for k in ("domain", "q", "a")) for x in qa
    ):
        raise _fail(where, "qa", "expected a list of {domain, q, a} strings")
    cot = obj.get("cot", {})
    if not isinstance(cot, dict) or any(not isinstance(v, str) for v in cot.values()):
        raise _fail(where, "cot", "expected {short, long} strings")
    cot_mode = obj.get("cot_mode")
    if cot_mode is not None:
        _str(cot_mode, where, "cot_mode", COT_MODES)
    return PlanningSample(
        id=sid, scene=scene, images=images, ego_history=history, ego_status=status, command=command,
        future=future, future_mask=[int(m) for m in mask], meta_action=meta, agents=agents, qa=qa, cot=cot,
        cot_mode=cot_mode, root=root,
    )


def require_file(path: str | os.PathLike, missing: str = "no such file") -> Path:
    """`path` as a Path when it is a regular file; else a DataError naming it: 'PATH: is a directory, not a file',
    'PATH: not a regular file' (a device such as /dev/null, a pipe, a socket), or 'PATH: <missing>' (default 'no
    such file'). Every reader of a user's file goes through this."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a file")
    if path.exists() and not path.is_file():
        raise DataError(f"{path}: not a regular file (a device, pipe or socket)")
    if not path.is_file():
        raise DataError(f"{path}: {missing}")
    return path


def _not_utf8(path: Path) -> DataError:
    """'PATH:LINE: not UTF-8 text' for the first line of `path` that does not decode (no UTF-8 sequence holds a
    newline byte, so decoding line by line finds it exactly). Only called once a decode has failed."""
    with open(path, "rb") as f:
        lineno = next((i for i, raw in enumerate(f, 1) if not _decodes(raw)), 1)
    return DataError(f"{path}:{lineno}: not UTF-8 text")


def _decodes(raw: bytes) -> bool:
    try:
        raw.decode("utf-8")
        return True
    except UnicodeDecodeError:
        return False


def read_text(path: str | os.PathLike, missing: str = "no such file") -> str:
    """The whole of a user's text file (`require_file`'s errors); a file that is not UTF-8 (a gzip, an image)
    raises DataError 'PATH:LINE: not UTF-8 text'."""
    path = require_file(path, missing)
    try:
        with open(path, encoding="utf-8") as f:
            return f.read()
    except UnicodeDecodeError:
        raise _not_utf8(path) from None


def _lines(path: Path) -> Iterator[tuple[int, str]]:
    """(line number, line) of a UTF-8 text file, read lazily; bytes that are not UTF-8 raise DataError."""
    with open(path, encoding="utf-8") as f:
        try:
            yield from enumerate(f, 1)
        except UnicodeDecodeError:
            raise _not_utf8(path) from None


def parse_json(text: str, where: str, position: bool = False) -> Any:
    """json.loads, with every way it can fail (bad syntax, an integer of more than 4,300 digits, nesting too deep
    for the decoder) as DataError 'WHERE: not valid JSON (...)'; `position` adds the syntax error's line and
    column (for a whole-file document)."""
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        at = f" at line {e.lineno} column {e.colno}" if position else ""
        raise DataError(f"{where}: not valid JSON ({e.msg}{at})") from None
    except (ValueError, RecursionError) as e:
        reason = "nested too deeply" if isinstance(e, RecursionError) else str(e).split(":")[0]
        raise DataError(f"{where}: not valid JSON ({reason})") from None


def read_json(path: str | os.PathLike, missing: str = "no such file") -> Any:
    """A user's whole-file JSON document, with `read_text`'s and `parse_json`'s one-line errors."""
    return parse_json(read_text(path, missing), str(path), position=True)


def iter_jsonl(path: str | os.PathLike) -> Iterator[tuple[str, Any]]:
    """(where, decoded object) for each non-blank line; `where` is 'FILE:LINE'. A missing path, a directory, bytes
    that are not UTF-8 and bad JSON raise DataError."""
    path = require_file(path)
    for lineno, line in _lines(path):
        if not line.strip():
            continue
        where = f"{path}:{lineno}"
        yield where, parse_json(line, where)


def iter_samples(path: str | os.PathLike, check_images: bool = False) -> Iterator[PlanningSample]:
    """Read and validate a JSONL dataset line by line. Blank lines are skipped."""
    root = str(Path(path).parent)
    for where, obj in iter_jsonl(path):
        s = sample_from_json(obj, where, root)
        if check_images:
            for i, p in enumerate(s.image_paths()):
                if p.is_dir():
                    raise _fail(where, f"images[{i}].path", f"image file {p} is a directory, not a file")
                if not p.is_file():
                    raise _fail(where, f"images[{i}].path", f"image file {p} does not exist")
                problem = _unreadable(p)
                if problem:
                    raise _fail(where, f"images[{i}].path", f"image file {p} cannot be read ({problem})")
        yield s


def _unreadable(path: Path) -> str:
    """Why Pillow cannot open `path` as an image ("" if it can). Only the header is read, so a file cut short in
    its pixels is found when they are decoded, not here."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path):
            return ""
    except (UnidentifiedImageError, OSError, SyntaxError) as e:
        return str(e).replace(str(path), "").strip(" '") or type(e).__name__


def read_samples(path: str | os.PathLike, check_images: bool = False) -> list[PlanningSample]:
    """Every sample of a JSONL dataset (`iter_samples`). A file without one (empty, or only blank lines) and a
    repeated id raise DataError: no command should run on nothing."""
    samples = list(iter_samples(path, check_images))
    if not samples:
        raise DataError(f"{path}: no samples")
    seen: set[str] = set()
    for s in samples:
        if s.id in seen:
            raise DataError(f"{path}: duplicate sample id {s.id!r}")
        seen.add(s.id)
    return samples


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether writing path `a` would replace file `b`: the same resolved path, or (both existing) the same file
    through a hard link."""
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    return a.exists() and b.exists() and os.path.samefile(a, b)


@functools.cache
def umask_mode() -> int:
    """The mode a new file gets under this process's umask: 0o666 & ~umask (0o644 under the usual 022).
    `tempfile.mkstemp` creates 0600 files, so a writer that renames one into place chmods it to this first.
    Read once (os.umask can only be read by setting it); call `umask_mode.cache_clear()` after changing it."""
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write to a temp file in the same directory, fsync, then rename over `path`. The file gets the mode an
    ordinary open() would give it (`umask_mode`), not mkstemp's 0600."""
    path = Path(path)
    if path.is_dir():
        raise DataError(f"{path}: is a directory, not a file")
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def write_jsonl(path: str | os.PathLike, records: Iterable[PlanningSample | dict]) -> int:
    """Write records atomically, one compact JSON object per line. Returns the number written."""
    lines = []
    for r in records:
        obj = r.to_json() if isinstance(r, PlanningSample) else r
        lines.append(json.dumps(obj, separators=(",", ":"), ensure_ascii=False))
    atomic_write_text(path, "".join(line + "\n" for line in lines))
    return len(lines)
