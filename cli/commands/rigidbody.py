"""`mvcap rigidbody define`: a rigid body from 3 or more fused markers of a take, into a bodies file or a config.

The body frame: origin at the markers' centroid (or `--origin-marker i`), z normal to the first three markers,
x towards the first one (`fusion.rigid.body_frame`); so list the markers in a deliberate order. Warns when the
new body is too alike another one already in the file or the config (`fusion.rigid.similar_bodies`).
Not here: finding the markers (`appliance.rigid_service.define_from_take`), tracking (`fusion.rigid`).
"""

from __future__ import annotations

import argparse

NAME = "rigidbody"
HELP = "define a rigid body (6 DOF) from markers of a take, into a bodies JSON file or the appliance config"


def _ids(text: str) -> list[int]:
    try:
        return [int(s) for s in text.split(",") if s.strip()]
    except ValueError as err:
        raise argparse.ArgumentTypeError(
            f"{text!r}: marker IDs are whole numbers separated by commas"
        ) from err


def add_arguments(p: argparse.ArgumentParser) -> None:
    sub = p.add_subparsers(dest="action", required=True, metavar="define")
    d = sub.add_parser("define", help="a body from the fused markers of one frame of a take")
    d.add_argument("--take", required=True, help="a .mcap recording with fused tracks")
    d.add_argument("--frame", type=int, required=True, help="frame index at which to read the markers")
    d.add_argument(
        "--markers", type=_ids, required=True, metavar="ID,ID,ID[,...]", help="fused marker IDs (≥ 3)"
    )
    d.add_argument("--name", required=True, help="the body's name (letters, digits, -, _, .)")
    d.add_argument("--origin-marker", type=int, help="put the origin on this marker (index in --markers)")
    out = d.add_mutually_exclusive_group(required=True)
    out.add_argument("--out", help="a bodies JSON file (created, or the body added to it)")
    out.add_argument("--config", help="an appliance config TOML to append a [[rigid_bodies]] table to")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from appliance.config import load_config
    from appliance.rigid_service import (
        define_from_take,
        definitions_from_config,
        load_definitions,
        save_definitions,
        toml_block,
    )
    from fusion.rigid import similar_bodies
    from mvcap.errors import ConfigError, DataFileError

    body = define_from_take(args.take, args.frame, args.markers, args.name, args.origin_marker)
    target = Path(args.out or args.config)
    if args.out:
        existing = load_definitions(target) if target.exists() else []
    else:
        existing = definitions_from_config(load_config(target))
    if body.name in {b.name for b in existing}:
        raise ConfigError(f"{target}: already defines a rigid body {body.name!r}; choose another --name")
    everything = [*existing, body]
    if args.out:
        save_definitions(target, everything)
    else:
        try:
            with open(target, "a", encoding="utf-8") as fh:
                fh.write(toml_block(body))
        except OSError as err:
            raise DataFileError(target, f"cannot append to the config ({err.strerror or err})") from err
        load_config(target)  # the file still loads
    for warning in similar_bodies(everything):
        if repr(body.name) in warning:
            print(f"warning: {warning}")  # noqa: T201 - CLI output
    print(f"rigid body {body.name}: {body.n_markers} markers, origin {body.origin} → {target}")  # noqa: T201
    return 0
