"""`mvcap process`: run the subsystems and the fusion offline on recorded 2D blobs (an .npz or an MCAP take).

The .npz layout is that of `multiview/*/detections_2d.npz`: `frame` (N,), `cam` (N,), `xy` (N, 2) distorted
pixels, `rate_hz`; output frames keep the file's frame numbers. An MCAP recording is retracked from its raw
`/cameras/*/blobs` (its rig is used unless `--calibration` is given). When the rig names no binocular pairs,
every camera pair whose lines of sight to the volume centre are 10°–150° apart becomes a subsystem
(`--partners K` keeps each camera's K best partners instead; see `fusion.tracker.auto_pairs`). `nview` tracks an
unknown number of markers unless `--markers N` or `--known-n` gives a prior; `paper` needs n (the file's labels).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from cli.options import non_negative_int, positive_float, positive_int
from mvcap.options import parse_options

NAME = "process"
HELP = "retrack recorded 2D blobs (detections .npz or an MCAP recording) into fused marker tracks"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--detections", required=True, help="detections_2d.npz or a .mcap recording")
    p.add_argument("--calibration", help="rig JSON or multiview calibration.json (optional for .mcap)")
    p.add_argument("--fps", type=positive_float, help="frame rate, Hz (default: from the file)")
    p.add_argument(
        "--markers", type=positive_int,
        help="a prior marker count n (nview default: n unknown; paper default: the file's labels)",
    )  # fmt: skip
    p.add_argument(
        "--known-n", action="store_true",
        help="nview: take n from the file's labels (or a simulated take's scene) as a prior, IDs reserved",
    )  # fmt: skip
    p.add_argument(
        "--mode",
        default="nview",
        help="fusion mode: nview (N-view, the default) or paper (Zheng et al. as published)",
    )
    p.add_argument(
        "--partners",
        type=non_negative_int,
        default=0,
        help="auto pairs: best partners per camera (0 = all pairs)",
    )
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="tracker/fusion option, e.g. eps1_mm=30 or gate_px=8 (repeatable)")  # fmt: skip
    p.add_argument(
        "--bodies", metavar="BODIES.json",
        help="rigid bodies to track (`mvcap rigidbody define`); default: those the .mcap was tracked with",
    )  # fmt: skip
    p.add_argument(
        "--markerset", metavar="SET.json",
        help="label the fused tracks with this marker set (`mvcap markerset learn`); default: unlabelled",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output .mcap")


def run(args: argparse.Namespace) -> int:
    from appliance.offline import load_take, recording_body_definitions, run_offline
    from appliance.rigid_service import load_definitions
    from fusion.markerset import load_markerset

    src = Path(args.detections)
    options = parse_options(args.option)
    need_n = args.mode != "nview" or args.known_n or bool(args.markers)  # nview: n unknown by default
    take = load_take(src, args.calibration, args.partners, args.fps or 0.0, args.markers or 0, need_n)
    rig = take.rig
    labels = take.labels if need_n else []
    meta = {"source": str(src), "command": "process", "pairs": [list(p) for p in rig.pairs]}
    bodies = load_definitions(args.bodies) if args.bodies else recording_body_definitions(src)
    n = run_offline(
        take.frames, rig, labels, take.rate_hz, Path(args.out), args.mode, options, meta,
        take.marker_diameter_mm, bodies, load_markerset(args.markerset) if args.markerset else None,
        take.epoch_offset_ns,
    )  # fmt: skip
    print(f"processed {n} frame sets with {len(rig.pairs)} subsystems → {args.out}")  # noqa: T201 - CLI output
    return 0
