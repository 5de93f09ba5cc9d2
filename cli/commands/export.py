"""`mvcap export`: write a recording's fused marker tracks as C3D, TRC or CSV (mm, world frame, gaps kept)."""

from __future__ import annotations

import argparse

NAME = "export"
HELP = "export fused marker tracks of a recording to C3D, TRC or CSV"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a .mcap recording")
    p.add_argument("--format", required=True, choices=("c3d", "trc", "csv"), help="output format")
    p.add_argument("--out", required=True, help="output file")
    p.add_argument("--include-predicted", action="store_true", help="write predicted samples instead of gaps")
    p.add_argument(
        "--up",
        choices=("x", "y", "z"),
        help="rotate the points so this axis is up (default: the recording's, z for mvcap rigs; y for OpenSim)",
    )
    p.add_argument(
        "--bodies", action="store_true",
        help="export the rigid bodies' 6-DOF poses instead of the markers (csv only: per body x, y, z mm, "
        "qx, qy, qz, qw, rms_mm, markers, status)",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from appliance.export import export_bodies_csv, export_recording
    from mvcap.errors import ConfigError

    if args.bodies:
        if args.format != "csv" or args.up:
            raise ConfigError("--bodies writes a CSV in the recording's frame: give --format csv and no --up")
        n = export_bodies_csv(args.recording, args.out, include_predicted=args.include_predicted)
        print(f"exported {n} frames of rigid-body poses → {args.out}")  # noqa: T201 - CLI output
        return 0
    n = export_recording(
        args.recording, args.format, args.out, include_predicted=args.include_predicted, up=args.up
    )
    print(f"exported {n} frames → {args.out}")  # noqa: T201 - CLI output
    return 0
