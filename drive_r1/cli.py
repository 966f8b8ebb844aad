"""The `drive-r1` command. Each subcommand lives in its own module and is imported only when used.

Errors a user can cause (bad files, keys, values) are printed as one line on stderr with exit code 2.
"""

from __future__ import annotations

import importlib
import sys

# command words -> (module, function, one-line help). The function takes argv (the rest of the line).
COMMANDS: dict[tuple[str, ...], tuple[str, str, str]] = {
    ("generate",): ("vlm.cli", "main", "generate text from a checkpoint (drive-r1 or HF Qwen2)"),
    ("data", "synth"): ("data.cli", "main_synth", "write the built-in synthetic driving world"),
    ("data", "nuscenes"): ("data.nuscenes", "main", "convert nuScenes JSON tables to planning samples"),
    ("data", "drivelm"): ("data.drivelm", "main", "convert DriveLM-nuScenes QA to planning samples"),
    ("data", "rp-cot"): ("data.rpcot", "main", "draft short and long RP-CoT from a real sample's annotations"),
    ("data", "fast-slow"): ("drive_r1.recipes.fastslow", "main", "split training scenes into short / long CoT by difficulty"),
    ("score",): ("rewards.cli", "main", "score predictions: L2, collision and rewards"),
    ("train", "sft"): ("drive_r1.recipes.sft", "main", "supervised fine-tuning from a TOML config"),
    ("train", "grpo"): ("drive_r1.recipes.grpo", "main", "GRPO from a TOML config"),
    ("eval",): ("drive_r1.recipes.evaluate", "main", "generate on val and score, with and without images"),
    ("eval-qa",): ("drive_r1.recipes.qa_probe", "main", "stage-1 QA answer NLL with and without the images"),
    ("viz",): ("drive_r1.viz", "main", "draw predictions and training curves as PNGs"),
}


class UserError(Exception):
    """An error caused by the user's input; printed as one line, exit code 2."""


def _usage(group: str = "") -> str:
    """The command list; with `group` ("train", "data") only that group's commands."""
    lines = ["usage: drive-r1 COMMAND [ARGS] (COMMAND --help for details)", "", "commands:"]
    for words, (_, _, help_) in COMMANDS.items():
        if not group or words[0] == group:
            lines.append(f"  {' '.join(words):<16} {help_}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    for n in (2, 1):
        words = tuple(argv[:n])
        if words in COMMANDS:
            module, func, _ = COMMANDS[words]
            rest = argv[n:]
            break
    else:
        if argv[0] in {w[0] for w in COMMANDS if len(w) > 1} and (len(argv) == 1 or argv[1] in ("-h", "--help")):
            print(_usage(argv[0]))  # `drive-r1 train --help`: the group's commands
            return 0
        print(f"drive-r1: error: unknown command {' '.join(argv[:2])!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    fn = getattr(importlib.import_module(module), func)
    try:
        rc = fn(rest)
    except (UserError, ValueError, KeyError, OSError) as e:
        # ValueError covers data.DataError and config errors; OSError covers missing/unreadable files.
        msg = str(e) if not isinstance(e, KeyError) else f"missing key {e}"
        if isinstance(e, OSError) and e.filename is not None and e.strerror:  # "PATH: Not a directory", no errno
            msg = f"{e.filename}: {e.strerror}" + (f" (and {e.filename2})" if e.filename2 is not None else "")
        first = (msg.strip() or type(e).__name__).splitlines()[0]
        print(f"drive-r1: error: {first}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("drive-r1: interrupted", file=sys.stderr)
        return 130
    return int(rc or 0)


if __name__ == "__main__":
    sys.exit(main())
