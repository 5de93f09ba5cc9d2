"""`mvcap detect`: detect marker blobs in PNG/JPEG images (or render folders) and write them to a CSV.

One row per blob: `image,camera,frame,x_px,y_px,area_px,radius_px,roundness,peak,merged`. The camera is the
image's folder name (as `mvcap render` lays them out), the frame the file name's number (-1 if it has none).
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from mvcap.errors import ConfigError, DataFileError

NAME = "detect"
HELP = "detect marker blobs in PNG/JPEG images and write a CSV"
DESCRIPTION = "Detect bright marker blobs (sub-pixel centroids) in 8-bit images or folders of them."
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
COLUMNS = ("image", "camera", "frame", "x_px", "y_px", "area_px", "radius_px", "roundness", "peak", "merged")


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


def collect_images(inputs: list[str]) -> list[Path]:
    """The image files named or found (recursively, sorted) in the folders named."""
    found: list[Path] = []
    for text in inputs:
        path = Path(text)
        if path.is_dir():
            found += sorted(p for p in path.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())
        elif path.is_file():
            if path.suffix.lower() not in IMAGE_SUFFIXES:
                raise DataFileError(path, f"not a PNG or JPEG image (expected {', '.join(IMAGE_SUFFIXES)})")
            found.append(path)
        else:
            raise DataFileError(path, "no such image file or folder")
    if not found:
        raise ConfigError(f"no PNG/JPEG images found in {', '.join(inputs)}")
    return found


def _read_mono(path: Path) -> object:
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataFileError(path, "cannot be decoded as an image (corrupt or not an image)")
    if image.dtype != "uint8":
        raise DataFileError(path, f"is {image.dtype}; mvcap detects 8-bit images, convert it to 8-bit first")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    return image


def run(args: argparse.Namespace) -> int:
    from mvcap.detection import DetectionConfig, detect_blobs

    config = DetectionConfig(
        threshold=args.threshold,
        min_area_px=args.min_area,
        max_area_px=args.max_area,
        max_elongation=args.max_elongation,
    )
    images = collect_images(list(args.inputs))
    cameras = sorted({p.parent.name for p in images})
    out = Path(args.out)
    n_blobs = n_merged = 0
    try:
        handle = out.open("w", newline="", encoding="utf-8")
    except OSError as err:
        raise DataFileError(out, f"cannot be written ({err.strerror})") from err
    with handle:
        writer = csv.writer(handle)
        writer.writerow(COLUMNS)
        for path in images:
            frame = int(path.stem) if path.stem.isdigit() else -1
            blobs = detect_blobs(_read_mono(path), cameras.index(path.parent.name), frame, 0, config)  # type: ignore[arg-type]
            for i in range(len(blobs)):
                writer.writerow([
                    str(path), path.parent.name, frame,
                    f"{blobs.xy_px[i, 0]:.4f}", f"{blobs.xy_px[i, 1]:.4f}", f"{blobs.area_px[i]:.1f}",
                    f"{blobs.radius_px[i]:.3f}", f"{blobs.roundness[i]:.3f}", f"{blobs.peak[i]:.0f}",
                    int(blobs.merged[i]),
                ])  # fmt: skip
            n_blobs += len(blobs)
            n_merged += int(blobs.merged.sum())
    print(  # noqa: T201 - the command's own output
        f"{len(images)} images from {len(cameras)} camera folder(s): {n_blobs} blobs "
        f"({n_blobs / len(images):.1f} per image, {n_merged} flagged merged) → {out}",
        file=sys.stdout,
    )
    return 0
