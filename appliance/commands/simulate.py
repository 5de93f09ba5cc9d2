"""`mvcap simulate`: a synthetic take end to end: mock cameras → detection → subsystems → fusion → MCAP.

Frame k of the output is frame `--start` + k of the scene, and its `frame_index` is that scene frame, so
`mvcap evaluate --truth scene:NAME` lines up by frame index. Presets are placed around the motion's bounding box
for `c3d:`/`trc:` scenes (`drivers.mock.rig_for_scene`).
"""

from __future__ import annotations

import argparse
from collections.abc import Iterator
from pathlib import Path
from typing import Any

NAME = "simulate"
HELP = "simulate a take: mock cameras, blob detection, binocular subsystems and fusion into an MCAP recording"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scene", required=True, help="walk, paper, c3d:PATH or trc:PATH")
    p.add_argument("--rig", default="paper", help="paper, ring or a rig JSON file (default: paper)")
    p.add_argument("--frames", type=int, required=True, help="number of frame sets")
    p.add_argument("--start", type=int, default=0, help="first scene frame (default 0)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument("--ghosts", type=float, default=0.0, help="ghost blobs per camera frame (default 0)")
    p.add_argument(
        "--mode",
        default="nview",
        help="fusion mode: nview (N-view, the default) or paper (Zheng et al. as published)",
    )
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="tracker/fusion option")
    p.add_argument("--out", required=True, help="output .mcap")


def _frames(renderer: Any, rig: Any, start: int, n: int, rate_hz: float) -> Iterator[tuple[int, list[Any]]]:
    from mvcap.detection import detect_blobs

    for k in range(n):
        f = start + k
        t_ns = round(f / rate_hz * 1e9)
        yield f, [detect_blobs(renderer.render(i, f), cam.id, f, t_ns) for i, cam in enumerate(rig.cameras)]


def run(args: argparse.Namespace) -> int:
    from appliance.commands.process import parse_options, run_offline
    from drivers.mock import MockRenderer, rig_for_scene
    from mvcap.errors import ConfigError
    from mvcap.world import get_scene

    scene = get_scene(args.scene, args.seed)
    if args.frames <= 0 or args.start < 0:
        raise ConfigError("--frames must be positive and --start not negative")
    if args.start + args.frames > scene.n_frames:
        raise ConfigError(
            f"scene {args.scene} has {scene.n_frames} frames; --start {args.start} + --frames {args.frames} "
            "runs past its end"
        )
    rig = rig_for_scene(args.rig, scene)
    renderer = MockRenderer(rig, scene, seed=args.seed, ghosts_per_frame=args.ghosts)
    labels = [f"M{i:02d}" for i in range(scene.n_markers)]
    meta = {
        "command": "simulate",
        "scene": args.scene,
        "scene_labels": list(scene.labels),
        "start": args.start,
        "seed": args.seed,
        "rig_spec": args.rig,
    }
    frames = _frames(renderer, rig, args.start, args.frames, scene.rate_hz)
    n = run_offline(
        frames, rig, labels, scene.rate_hz, Path(args.out), args.mode, parse_options(args.option), meta,
        scene.marker_diameter_mm,
    )  # fmt: skip
    print(f"simulated {n} frame sets of {args.scene} with rig {rig.name} → {args.out}")  # noqa: T201 - CLI output
    return 0
