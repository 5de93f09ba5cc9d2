"""`mvcap simulate`: a synthetic take end to end: mock cameras → detection → subsystems → fusion → MCAP.

Frame k of the output is frame `--start` + k of the scene, and its `frame_index` is that scene frame, so
`mvcap evaluate --truth scene:NAME` lines up by frame index. Presets are placed around the motion's bounding box
for `c3d:`/`trc:` scenes (`mvcap.world.resolve_rig`). `nview` tracks an unknown number of markers unless
`--markers N` or `--known-n` (the scene's count) gives a prior; `paper` always gets the scene's count.
`--marker-mm` sets the marker size of any scene (files do not store it).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

from cli.options import non_negative_float
from mvcap.options import parse_options

NAME = "simulate"
HELP = "simulate a take: mock cameras, blob detection, binocular subsystems and fusion into an MCAP recording"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--scene", required=True, help="walk, paper, drone, twins, walk+prop, c3d:PATH or trc:PATH"
    )
    p.add_argument("--rig", default="paper", help="paper, ring or a rig JSON file (default: paper)")
    p.add_argument("--frames", type=int, required=True, help="number of frame sets")
    p.add_argument("--start", type=int, default=0, help="first scene frame (default 0)")
    p.add_argument("--seed", type=int, default=0, help="noise seed (default 0)")
    p.add_argument(
        "--ghosts", type=non_negative_float, default=0.0, help="ghost blobs per camera frame (default 0)"
    )
    p.add_argument(
        "--mode",
        default="nview",
        help="fusion mode: nview (N-view, the default) or paper (Zheng et al. as published)",
    )
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE", help="tracker/fusion option")
    p.add_argument(
        "--markers", type=int, default=0,
        help="a prior marker count n for nview (default: n unknown; paper: the scene's count)",
    )  # fmt: skip
    p.add_argument("--known-n", action="store_true", help="nview: the scene's marker count as a prior n")
    p.add_argument(
        "--marker-mm", type=non_negative_float, default=0.0,
        help="marker diameter, mm (default: the scene's, 25 for the built-in scenes and files)",
    )  # fmt: skip
    p.add_argument(
        "--bodies", metavar="BODIES.json",
        help="rigid bodies to track (`mvcap rigidbody define`); default: the scene's own (drone, twins, "
        "walk+prop)",
    )  # fmt: skip
    p.add_argument(
        "--markerset", metavar="SET.json",
        help="label the fused tracks with this marker set (`mvcap markerset learn`); default: unlabelled",
    )  # fmt: skip
    p.add_argument(
        "--workers", type=int, default=0,
        help="detect in this many worker processes, frames in shared memory (0 = in this process)",
    )  # fmt: skip
    p.add_argument("--out", required=True, help="output .mcap")


def run(args: argparse.Namespace) -> int:
    from appliance.offline import run_offline, scene_body_definitions, simulated_frames
    from appliance.rigid_service import load_definitions
    from drivers.mock import MockRenderer
    from fusion.markerset import load_markerset
    from mvcap.errors import ConfigError
    from mvcap.world import get_scene, resolve_rig

    scene = get_scene(args.scene, args.seed)
    if args.frames <= 0 or args.start < 0:
        raise ConfigError("--frames must be positive and --start not negative")
    if args.start + args.frames > scene.n_frames:
        raise ConfigError(
            f"scene {args.scene} has {scene.n_frames} frames; --start {args.start} + --frames {args.frames} "
            "runs past its end"
        )
    if args.marker_mm > 0:
        scene = dataclasses.replace(scene, marker_diameter_mm=float(args.marker_mm))
    rig = resolve_rig(args.rig, scene)
    renderer = MockRenderer(rig, scene, seed=args.seed, ghosts_per_frame=args.ghosts)
    # n: unknown to nview unless asked (a prior); the paper's method needs it (the scene's own count).
    n_prior = args.markers or (scene.n_markers if args.known_n or args.mode != "nview" else 0)
    labels = [f"M{i:02d}" for i in range(n_prior)]
    meta = {
        "command": "simulate",
        "scene": args.scene,
        "scene_labels": list(scene.labels),
        "start": args.start,
        "seed": args.seed,
        "rig_spec": args.rig,
        "marker_mm": scene.marker_diameter_mm,
    }
    if args.workers < 0:
        raise ConfigError(f"--workers must be 0 (detect in this process) or more, got {args.workers}")
    frames = simulated_frames(renderer, rig, args.start, args.frames, scene.rate_hz, args.workers)
    bodies = load_definitions(args.bodies) if args.bodies else scene_body_definitions(scene)
    n = run_offline(
        frames, rig, labels, scene.rate_hz, Path(args.out), args.mode, parse_options(args.option), meta,
        scene.marker_diameter_mm, bodies, load_markerset(args.markerset) if args.markerset else None,
    )  # fmt: skip
    print(f"simulated {n} frame sets of {args.scene} with rig {rig.name} → {args.out}")  # noqa: T201 - CLI output
    return 0
