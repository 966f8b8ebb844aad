"""DriveLM-nuScenes -> planning samples with stage-1 QA, joined to the nuScenes tables for trajectories.

    drive-r1 data drivelm --json FILE --nuscenes DATAROOT --out DIR [--version V] [--name NAME]
                          [--all-cameras] [--skip-image-check]

reads DriveLM's published structure

    {scene_token: {scene_description, key_frames: {sample_token: {key_object_infos,
        QA: {perception, prediction, planning, behavior: [{Q, A, C, con_up, con_down, cluster, layer}]},
        image_paths: {CAM_FRONT, ...}}}}}

and writes DIR/{NAME}.jsonl (NAME defaults to the JSON file's stem). Each key frame becomes the nuScenes reader's
sample for that sample token (`data.nuscenes.Converter.sample`: history, future, mask, status, agents, images from
the nuScenes tables), with its QA as `qa` entries. Domains (data.schema.QA_DOMAINS):
  perception -> element recognition   (what and where the objects are)
  prediction -> target attributes     (what the objects will do)
  planning   -> ego decision          (what the ego should do about them)
  behavior   -> ego decision          (the ego's own motion)
DriveLM's graph links (C, con_up, con_down, cluster, layer), key_object_infos and scene_description are not
kept: the schema has no place for them. Object tags such as <c1,CAM_BACK,1088.3,497.5> stay in the text as
DriveLM wrote them.

A key frame whose sample token is not in the nuScenes sample table (DriveLM built on another version) is skipped
with one warning line giving the count and the first token; if none are found it is an error. A key frame listed
under a scene token other than its sample's scene, or whose image_paths CAM_FRONT file is not the nuScenes one, is
an error: the join would be wrong.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any

from .nuscenes import CAMERAS, VERSIONS, Converter, NuScenesDB, read_json, warn
from .schema import DataError, PlanningSample, atomic_write_text, same_file, write_jsonl

QA_DOMAIN = {
    "perception": "element recognition",
    "prediction": "target attributes",
    "planning": "ego decision",
    "behavior": "ego decision",
}


def _obj(v: Any, where: str) -> dict:
    if not isinstance(v, dict):
        raise DataError(f"{where}: expected an object, got {type(v).__name__}")
    return v


def qa_entries(qa: Any, where: str) -> list[dict[str, str]]:
    """DriveLM's QA block -> [{domain, q, a}] in the order perception, prediction, planning, behavior."""
    qa = _obj(qa, where)
    unknown = sorted(set(qa) - set(QA_DOMAIN))
    if unknown:
        raise DataError(f"{where}: unknown QA group {unknown[0]!r} (expected {list(QA_DOMAIN)})")
    out = []
    for group, domain in QA_DOMAIN.items():
        items = qa.get(group, [])
        if not isinstance(items, list):
            raise DataError(f"{where}.{group}: expected a list")
        for j, item in enumerate(items):
            w = f"{where}.{group}[{j}]"
            item = _obj(item, w)
            for k in ("Q", "A"):
                if not isinstance(item.get(k), str):
                    raise DataError(f"{w}.{k}: expected a string, got {item.get(k)!r}")
            out.append({"domain": domain, "q": item["Q"].strip(), "a": item["A"].strip()})
    return out


def default_version(dataroot: Path) -> str:
    for v in ("v1.0-trainval", "v1.0-mini"):  # DriveLM-nuScenes is built on trainval
        if (dataroot / v).is_dir():
            return v
    raise DataError(f"{dataroot}: holds neither v1.0-trainval/ nor v1.0-mini/ (pass --version)")


def convert(drivelm: Any, json_path: Path, conv: Converter) -> tuple[list[PlanningSample], list[str]]:
    """(samples in file order, sample tokens not found in nuScenes)."""
    root = _obj(drivelm, str(json_path))
    samples, missing = [], []
    for scene_token, scene in root.items():
        ws = f"{json_path}: {scene_token}"
        frames = _obj(_obj(scene, ws).get("key_frames"), f"{ws}.key_frames")
        for sample_token, frame in frames.items():
            wf = f"{ws}.key_frames.{sample_token}"
            frame = _obj(frame, wf)
            rec = conv.db.t["sample"].rows.get(sample_token)
            if rec is None:
                missing.append(sample_token)
                continue
            if rec.get("scene_token") != scene_token:
                raise DataError(f"{wf}: the nuScenes sample belongs to scene {rec.get('scene_token')!r}, "
                                f"not {scene_token!r}")
            s = conv.sample(sample_token, f"{json_path} key frame")
            _check_front_image(frame.get("image_paths"), s, conv, wf)
            s.qa = qa_entries(frame.get("QA"), f"{wf}.QA")
            samples.append(s)
    return samples, missing


def _check_front_image(paths: Any, s: PlanningSample, conv: Converter, where: str) -> None:
    if paths is None:
        return
    front = _obj(paths, f"{where}.image_paths").get("CAM_FRONT")
    if front is None:
        return
    sd = conv.db.keyframe_record(s.id, "CAM_FRONT")
    expect = os.path.basename(sd["filename"])
    if not isinstance(front, str) or os.path.basename(front) != expect:
        raise DataError(f"{where}.image_paths.CAM_FRONT: {front!r} is not the sample's nuScenes image {expect!r}")


def output_name(name: str | None, json_path: Path) -> str:
    """The output file stem: --name, else the JSON file's stem. A --name that is empty, '.' or '..', or that holds a
    path separator, would write outside --out or a hidden file, so it is refused."""
    if name is None:
        return json_path.stem
    seps = {"/", os.sep} | ({os.altsep} if os.altsep else set())
    if name in ("", ".", "..") or any(c in name for c in seps):
        raise DataError(f"--name {name!r}: expected a file stem, not a path (no '/', not empty, '.' or '..')")
    return name


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="drive-r1 data drivelm", description=__doc__.splitlines()[0])
    ap.add_argument("--json", required=True, help="DriveLM-nuScenes QA file, e.g. v1_1_train_nus.json")
    ap.add_argument("--nuscenes", required=True, help="nuScenes dataroot (holds v1.0-*/ and samples/)")
    ap.add_argument("--out", required=True, help="output directory")
    ap.add_argument("--version", choices=VERSIONS,
                    help="nuScenes version; default: trainval if present, else mini")
    ap.add_argument("--name", help="output file stem; default: the JSON file's stem")
    ap.add_argument("--all-cameras", action="store_true", help="all six cameras instead of CAM_FRONT")
    ap.add_argument("--skip-image-check", action="store_true", help="do not require the image files to exist")
    args = ap.parse_args(argv)

    json_path, dataroot, out = Path(args.json), Path(args.nuscenes), Path(args.out)
    name = output_name(args.name, json_path)
    jsonl, meta_json = out / f"{name}.jsonl", out / f"{name}.meta.json"
    for path in (jsonl, meta_json):
        if same_file(path, json_path):
            raise DataError(f"{path}: would overwrite --json {json_path} (the input is never overwritten); "
                            "choose another --name or --out")
    drivelm = read_json(json_path, "DriveLM file")
    db = NuScenesDB(dataroot, args.version or default_version(dataroot))
    conv = Converter(db, out, CAMERAS if args.all_cameras else ("CAM_FRONT",), not args.skip_image_check)
    samples, missing = convert(drivelm, json_path, conv)
    total = len(samples) + len(missing)
    if not samples:
        raise DataError(f"{json_path}: none of its {total} key frames is a sample in {db.t['sample'].path}")
    if missing:
        warn(f"{json_path}: skipped {len(missing)} of {total} key frames whose sample token is not in "
             f"{db.t['sample'].path} (first: {missing[0]})")
    write_jsonl(jsonl, samples)
    meta = {"source": "drivelm", "json": str(json_path), "nuscenes_version": db.table_dir.name,
            "key_frames": total, "skipped_missing_sample": len(missing), "qa": sum(len(s.qa) for s in samples),
            "cameras": list(conv.cameras), **conv.stats}
    atomic_write_text(meta_json, json.dumps(meta, indent=2) + "\n")
    print(f"wrote {len(samples)} samples with {meta['qa']} QA pairs to {jsonl}"
          + (f" ({len(missing)} key frames skipped)" if missing else ""))
    return 0


__all__ = ["QA_DOMAIN", "qa_entries", "convert", "default_version", "main"]
