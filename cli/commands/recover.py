"""`mvcap recover FILE [--out FIXED]`: make a take cut short (power loss, SIGKILL) readable again.

Everything up to the last complete chunk is kept (`appliance.recording.recover`).
"""

from __future__ import annotations

import argparse
from pathlib import Path

NAME = "recover"
HELP = "repair a truncated MCAP take so that it can be read (keeps all complete chunks)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="the truncated .mcap")
    parser.add_argument(
        "--out", metavar="FIXED", help="where to write the repaired file (default FILE.recovered.mcap)"
    )


def run(args: argparse.Namespace) -> int:
    from appliance.recording import recover
    from mvcap.errors import DataFileError

    src = Path(args.file)
    if not src.is_file():
        raise DataFileError(src, "no such file")
    dst = Path(args.out) if args.out else src.with_name(src.stem + ".recovered.mcap")
    if dst.resolve() == src.resolve():
        raise DataFileError(dst, "--out must differ from the file being recovered")
    n = recover(src, dst)
    print(f"{dst}: {n} messages recovered from {src}")  # noqa: T201 - the command's output
    return 0
