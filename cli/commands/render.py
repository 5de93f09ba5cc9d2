"""`mvcap render`: render mock camera frames of a scene to PNG files, optionally with the detections drawn.

Writes `OUT/<camera name>/<scene frame, 6 digits>.png` for every camera of the rig, so a person can look at
what the mock cameras see. With `--overlay` the frames are colour: detected blobs circled (green, orange if
merged) and the true marker positions crossed (red), so misses and ghosts are visible.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from cli.options import non_negative_float
from mvcap.errors import ConfigError

if TYPE_CHECKING:
    from mvcap.geometry import Rig

NAME = "render"
HELP = "render mock camera frames of a scene to PNG files"
DESCRIPTION = (
    "Render what the mock cameras of a rig see of a scene (walk, paper, wand, lframe, c3d:PATH, trc:PATH) "
    "as 8-bit PNG frames, one folder per camera."
)
PROGRESS_EVERY_FRAMES = 25


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scene", default="walk", help="walk, paper, wand, lframe, c3d:PATH or trc:PATH (default walk)"
    )
    parser.add_argument(
        "--rig", default="paper", help="rig preset (paper, ring) or a rig JSON file (default paper)"
    )
    parser.add_argument(
        "--frames", type=int, default=30, help="number of scene frames to render (default 30)"
    )
    parser.add_argument("--start", type=int, default=0, help="first scene frame (default 0)")
    parser.add_argument("--seed", type=int, default=0, help="seed of noise and ghosts (default 0)")
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument(
        "--overlay", action="store_true", help="draw detected blobs and true markers in colour"
    )
    parser.add_argument(
        "--ghosts", type=non_negative_float, default=0.0, help="mean stray reflections per frame (default 0)"
    )
    parser.add_argument(
        "--noise", type=non_negative_float, default=2.0, help="sensor noise sigma in grey levels (default 2)"
    )
    parser.add_argument("--cameras", default="", help="comma-separated camera names to render (default all)")


def _check(args: argparse.Namespace) -> None:
    if args.frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {args.frames}")
    if args.start < 0:
        raise ConfigError(f"--start must be ≥ 0, got {args.start}")
    if args.seed < 0:
        raise ConfigError(f"--seed must be ≥ 0, got {args.seed}")
    if args.ghosts < 0 or args.noise < 0:
        raise ConfigError("--ghosts and --noise must be ≥ 0")


def _camera_indices(rig: Rig, names_text: str) -> list[int]:
    if not names_text:
        return list(range(len(rig)))
    out = []
    for name in (n.strip() for n in names_text.split(",") if n.strip()):
        if name not in [c.name for c in rig.cameras]:
            raise ConfigError(
                f"--cameras: rig {rig.name} has no camera {name!r} ({', '.join(c.name for c in rig.cameras)})"
            )
        out.append(rig.index(name))
    return out


def run(args: argparse.Namespace) -> int:
    from appliance.imagefiles import render_to_folders
    from drivers.mock import MockRenderer
    from mvcap.world import get_scene, resolve_rig

    _check(args)
    scene = get_scene(args.scene, args.seed)
    rig = resolve_rig(args.rig, scene)
    cameras = _camera_indices(rig, args.cameras)
    loops = bool(scene.meta.get("loop", False))
    if not loops and args.start + args.frames > scene.n_frames:
        raise ConfigError(
            f"scene {scene.name} has {scene.n_frames} frames; --start {args.start} + --frames {args.frames} runs past its end"
        )
    out = Path(args.out)
    renderer = MockRenderer(rig, scene, seed=args.seed, noise_sigma=args.noise, ghosts_per_frame=args.ghosts)

    def progress(done: int, written: int) -> None:
        if done % PROGRESS_EVERY_FRAMES == 0 and done < args.frames:
            print(f"render: {done}/{args.frames} frames ({written} images)", file=sys.stderr)  # noqa: T201

    frames = [(args.start + n) % scene.n_frames for n in range(args.frames)]
    written = render_to_folders(renderer, rig, cameras, frames, out, args.overlay, progress)
    print(  # noqa: T201 - the command's own output
        f"wrote {written} images ({len(cameras)} cameras × {args.frames} frames of scene {scene.name}, rig {rig.name}) to {out}"
    )
    return 0
