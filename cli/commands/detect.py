"""`mvcap detect`: detect marker blobs in PNG/JPEG images (or render folders) and write them to a CSV.

One row per blob: `image,camera,frame,x_px,y_px,area_px,radius_px,roundness,peak,merged`. The camera is the
image's folder name (as `mvcap render` lays them out), the frame the file name's number (-1 if it has none).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

NAME = "detect"
HELP = "detect marker blobs in PNG/JPEG images and write a CSV"
DESCRIPTION = "Detect bright marker blobs (sub-pixel centroids) in 8-bit images or folders of them."


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "inputs", nargs="+", metavar="IMAGES_OR_DIRS", help="image files or folders (searched recursively)"
    )
    parser.add_argument("--out", required=True, help="CSV file to write")
    parser.add_argument(
        "--threshold", type=int, default=60, help="grey level a blob pixel must exceed (default 60)"
    )
    parser.add_argument("--min-area", type=float, default=4.0, help="smallest blob in pixels (default 4)")
    parser.add_argument("--max-area", type=float, default=400.0, help="largest blob in pixels (default 400)")
    parser.add_argument(
        "--max-elongation", type=float, default=3.0, help="longest/shortest axis limit (default 3)"
    )


def run(args: argparse.Namespace) -> int:
    from appliance.imagefiles import collect_images, detect_to_csv
    from mvcap.detection import DetectionConfig

    config = DetectionConfig(
        threshold=args.threshold,
        min_area_px=args.min_area,
        max_area_px=args.max_area,
        max_elongation=args.max_elongation,
    )
    out = Path(args.out)
    done = detect_to_csv(collect_images(list(args.inputs)), config, out)
    print(  # noqa: T201 - the command's own output
        f"{done.images} images from {done.cameras} camera folder(s): {done.blobs} blobs "
        f"({done.blobs / done.images:.1f} per image, {done.merged} flagged merged) → {out}",
        file=sys.stdout,
    )
    return 0
