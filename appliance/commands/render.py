"""`mvcap render`: render mock camera frames of a scene to PNG files, optionally with the detections drawn.

Writes `OUT/<camera name>/<scene frame, 6 digits>.png` for every camera of the rig, so a person can look at
what the mock cameras see. With `--overlay` the frames are colour: detected blobs circled (green, orange if
merged) and the true marker positions crossed (red), so misses and ghosts are visible.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from mvcap.errors import ConfigError, DataFileError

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
        "--ghosts", type=float, default=0.0, help="mean stray reflections per frame (default 0)"
    )
    parser.add_argument(
        "--noise", type=float, default=2.0, help="sensor noise sigma in grey levels (default 2)"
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


def _out_dir(path_text: str) -> Path:
    out = Path(path_text)
    if out.exists() and not out.is_dir():
        raise DataFileError(out, "--out exists and is not a folder; give a folder path")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DataFileError(out, f"cannot create the output folder ({err.strerror})") from err
    return out


def _camera_indices(rig: Any, names_text: str) -> list[int]:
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


def overlay_image(image: Any, blobs: Any, truth_px: Any) -> Any:
    """A BGR copy of `image` with blobs circled (green; orange if merged) and true markers crossed (red)."""
    import cv2
    import numpy as np

    bgr = cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    shift = 4  # cv2 drawing with 1/16 px precision
    scale = 1 << shift
    for (x, y), r, merged in zip(
        blobs.xy_px.tolist(), blobs.radius_px.tolist(), blobs.merged.tolist(), strict=True
    ):
        colour = (0, 165, 255) if merged else (0, 220, 0)
        centre = (round(x * scale), round(y * scale))
        cv2.circle(bgr, centre, round((r + 3.5) * scale), colour, 1, cv2.LINE_AA, shift)
    for x, y in truth_px[np.isfinite(truth_px[:, 0])].tolist():
        cx, cy = round(x * scale), round(y * scale)
        arm = 3 * scale
        cv2.line(bgr, (cx - arm, cy), (cx + arm, cy), (40, 40, 255), 1, cv2.LINE_AA, shift)
        cv2.line(bgr, (cx, cy - arm), (cx, cy + arm), (40, 40, 255), 1, cv2.LINE_AA, shift)
    return bgr


def run(args: argparse.Namespace) -> int:
    import cv2

    from drivers.mock import MockRenderer, rig_for_scene
    from mvcap.detection import detect_blobs
    from mvcap.world import get_scene

    _check(args)
    scene = get_scene(args.scene, args.seed)
    rig = rig_for_scene(args.rig, scene)
    cameras = _camera_indices(rig, args.cameras)
    loops = bool(scene.meta.get("loop", False))
    if not loops and args.start + args.frames > scene.n_frames:
        raise ConfigError(
            f"scene {scene.name} has {scene.n_frames} frames; --start {args.start} + --frames {args.frames} runs past its end"
        )
    out = _out_dir(args.out)
    for c in cameras:
        (out / rig.cameras[c].name).mkdir(exist_ok=True)
    renderer = MockRenderer(rig, scene, seed=args.seed, noise_sigma=args.noise, ghosts_per_frame=args.ghosts)
    written = 0
    for n in range(args.frames):
        k = (args.start + n) % scene.n_frames
        for c in cameras:
            image = renderer.render(c, k)
            if args.overlay:
                image = overlay_image(image, detect_blobs(image, c, k, 0), renderer.truth_px(c, k))
            path = out / rig.cameras[c].name / f"{k:06d}.png"
            if not cv2.imwrite(str(path), image):
                raise DataFileError(path, "could not be written (disk full or not writable?)")
            written += 1
        if (n + 1) % PROGRESS_EVERY_FRAMES == 0 and n + 1 < args.frames:
            print(f"render: {n + 1}/{args.frames} frames ({written} images)", file=sys.stderr)  # noqa: T201
    print(  # noqa: T201 - the command's own output
        f"wrote {written} images ({len(cameras)} cameras × {args.frames} frames of scene {scene.name}, rig {rig.name}) to {out}"
    )
    return 0
