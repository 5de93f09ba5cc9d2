"""`mvcap markerset learn`: learn a marker set (segments, distances, spreads, joints) from a labelled take.

The take is a labelled C3D or TRC file, a tracks .npz with labels, or an MCAP recording with labelled fused
tracks (`appliance.offline.labelled_take`); `--frames A:B` keeps frames A..B-1 of it. The set is written as a
`mvcap-markerset` JSON file (`fusion.markerset`), for `--markerset` of simulate / process and `[fusion]
markerset` in the config. Not here: the learning itself (`fusion.markerset.learn_markerset`).
"""

from __future__ import annotations

import argparse

from cli.options import positive_float

NAME = "markerset"
HELP = "learn a marker set (rigid segments of named markers) from a labelled take, for automatic labelling"


def _frames(text: str) -> tuple[int | None, int | None]:
    a, sep, b = text.partition(":")
    try:
        if not sep:
            raise ValueError
        return (int(a) if a else None), (int(b) if b else None)
    except ValueError as err:
        raise argparse.ArgumentTypeError(f"{text!r}: give frames as A:B (first, one past the last)") from err


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="learn")
    d = sub.add_parser("learn", help="learn a marker set from a labelled take")
    d.add_argument("--take", required=True, help="a labelled .c3d, .trc, tracks .npz or .mcap")
    d.add_argument("--out", required=True, help="the marker-set JSON file to write")
    d.add_argument("--frames", type=_frames, default=(None, None), metavar="A:B", help="frames A..B-1 only")
    d.add_argument("--name", help="the set's name (default: the output file's stem)")
    d.add_argument(
        "--segment-sd-mm", type=positive_float, default=None,
        help="markers whose pairwise distances vary less than this (SD, mm) form a segment (default 6)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from appliance.offline import labelled_take
    from fusion.markerset import DEFAULT_SEGMENT_SD_MM, learn_markerset, save_markerset
    from mvcap.errors import ConfigError, DataFileError

    positions, labels, rate, up = labelled_take(args.take)
    a, b = args.frames
    part = positions[a:b]
    if part.shape[0] < 2:
        raise ConfigError(f"--frames {a}:{b} keeps {part.shape[0]} of the take's {positions.shape[0]} frames")
    meta: dict[str, object] = {
        "source": str(args.take),
        "frames": [a or 0, b if b is not None else positions.shape[0]],
    }
    if rate:
        meta["rate_hz"] = rate
    ms = learn_markerset(
        part, labels, name=args.name or Path(args.out).stem, up_axis=up,
        segment_sd_mm=args.segment_sd_mm or DEFAULT_SEGMENT_SD_MM, meta=meta,
    )  # fmt: skip
    try:
        save_markerset(ms, args.out)
    except OSError as err:
        raise DataFileError(args.out, f"cannot be written ({err.strerror or err})") from err
    in_segments = sum(len(s.markers) for s in ms.segments)
    print(  # noqa: T201 - CLI output
        f"learned {ms.name}: {len(ms.markers)} markers, {len(ms.segments)} segments holding {in_segments} of "
        f"them, {len(ms.joints)} joint links → {args.out}"
    )
    return 0
