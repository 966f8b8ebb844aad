"""`drive-r1 data synth`: write the built-in synthetic driving world as JSONL + PNGs + meta.json.

Layout: DIR/{train,val}.jsonl, DIR/images/{split}/{id}_{camera}.png (paths in the JSONL are relative to it), and
DIR/meta.json. Every file is written to a temporary name and renamed; the JSONL files are written after all of their
images and meta.json last, so a crash never leaves a JSONL that points at missing images.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from tqdm import tqdm

from .baselines import dataset_stats
from .schema import atomic_write_text, umask_mode, write_jsonl
from .world import CAMERAS, GENERATOR_VERSION, synth_sample


def _write_bytes(path: Path, data: bytes) -> None:
    """temp + rename without fsync: images are many and small; the JSONL that references them is fsynced. The
    image gets the umask's mode (`umask_mode`), not mkstemp's 0600."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, umask_mode())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def _parse(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="drive-r1 data synth", description=__doc__.splitlines()[0])
    p.add_argument("--out", required=True, help="output directory")
    p.add_argument("--train", type=int, default=4000, help="number of training samples (default 4000)")
    p.add_argument("--val", type=int, default=500, help="number of validation samples (default 500)")
    p.add_argument("--seed", type=int, default=0, help="world seed; the same seed gives byte-identical files")
    p.add_argument("--image-size", type=int, default=112, help="square image size in pixels (default 112)")
    p.add_argument("--cameras", default=",".join(CAMERAS), help=f"comma-separated subset of {','.join(CAMERAS)}")
    p.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    a = p.parse_args(argv)
    for name in ("train", "val"):
        if getattr(a, name) < 0:
            raise ValueError(f"--{name} must be >= 0, got {getattr(a, name)}")
    if a.train + a.val == 0:
        raise ValueError("--train and --val are both 0: nothing to write")
    if a.seed < 0:
        raise ValueError(f"--seed must be >= 0, got {a.seed}")
    if not 32 <= a.image_size <= 1024:
        raise ValueError(f"--image-size must be in [32, 1024], got {a.image_size}")
    cams = tuple(c.strip() for c in a.cameras.split(",") if c.strip())
    bad = [c for c in cams if c not in CAMERAS]
    if bad or not cams or len(set(cams)) != len(cams):
        raise ValueError(f"--cameras {a.cameras!r}: expected distinct names from {list(CAMERAS)}")
    a.cameras = cams
    return a


def main_synth(argv: list[str]) -> int:
    a = _parse(argv)
    out = Path(a.out)
    meta = {"generator": "drive-r1 synthetic world", "version": GENERATOR_VERSION, "seed": a.seed,
            "counts": {"train": a.train, "val": a.val}, "image_size": a.image_size, "cameras": list(a.cameras),
            "splits": {}}
    t0 = time.perf_counter()
    for split, n in (("train", a.train), ("val", a.val)):
        (out / "images" / split).mkdir(parents=True, exist_ok=True)
        samples, cues, cmds = [], [], []
        for i in tqdm(range(n), desc=f"synth {split}", unit="sample", disable=a.no_progress, file=sys.stderr):
            ss = synth_sample(a.seed, split, i, a.cameras, a.image_size)
            for im in ss.sample.images:
                _write_bytes(out / im["path"], ss.images[im["camera"]])
            samples.append(ss.sample)
            cues.append(ss.facts["cue"])
            cmds.append(ss.facts["stp3_command"])
        write_jsonl(out / f"{split}.jsonl", samples)
        meta["splits"][split] = dataset_stats(samples, cues, cmds)
    atomic_write_text(out / "meta.json", json.dumps(meta, indent=2, sort_keys=True) + "\n")
    dt = time.perf_counter() - t0
    n = a.train + a.val
    print(f"wrote {n} samples to {out} in {dt:.1f} s ({n / max(dt, 1e-9):.0f} samples/s)", file=sys.stderr)
    return 0
