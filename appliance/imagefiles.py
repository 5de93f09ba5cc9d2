"""Camera images as files: mock frames rendered to PNG folders, and PNG/JPEG images detected into a blob CSV.

Owns the on-disk layout `OUT/<camera name>/<scene frame, 6 digits>.png` (written by `render_to_folders`, read
back by `detect_to_csv`, which takes the camera from the folder name and the frame from the file name) and the
CSV columns. NOT here: rendering (`drivers.mock`), detecting (`mvcap.detection`), drawing (`mvcap.overlay`),
the command line (`cli.commands.render`, `cli.commands.detect`).
"""

from __future__ import annotations

import csv
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError, DataFileError
from mvcap.geometry import Rig

if TYPE_CHECKING:
    from drivers.mock import MockRenderer
    from mvcap.detection import DetectionConfig

ImageU8 = NDArray[np.uint8]
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg")
COLUMNS = ("image", "camera", "frame", "x_px", "y_px", "area_px", "radius_px", "roundness", "peak", "merged")


def output_folder(out: Path) -> Path:
    """`out`, created if missing; a `DataFileError` if it is a file or cannot be created."""
    if out.exists() and not out.is_dir():
        raise DataFileError(out, "--out exists and is not a folder; give a folder path")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise DataFileError(out, f"cannot create the output folder ({err.strerror})") from err
    return out


def render_to_folders(
    renderer: MockRenderer,
    rig: Rig,
    cameras: Sequence[int],
    scene_frames: Sequence[int],
    out: Path,
    overlay: bool = False,
    progress: Callable[[int, int], None] | None = None,
) -> int:
    """Write every camera's image of every scene frame as `out/<camera>/<frame>.png`; with `overlay`, in colour
    with the detections and the truth drawn. Calls `progress(frames done, images written)` after each frame.
    Returns the number of images written."""
    import cv2

    from mvcap.detection import detect_blobs
    from mvcap.overlay import overlay_image

    output_folder(out)
    for c in cameras:
        (out / rig.cameras[c].name).mkdir(exist_ok=True)
    written = 0
    for n, k in enumerate(scene_frames):
        for c in cameras:
            image = renderer.render(c, k)
            if overlay:
                image = overlay_image(image, detect_blobs(image, c, k, 0), renderer.truth_px(c, k))
            path = out / rig.cameras[c].name / f"{k:06d}.png"
            if not cv2.imwrite(str(path), image):
                raise DataFileError(path, "could not be written (disk full or not writable?)")
            written += 1
        if progress is not None:
            progress(n + 1, written)
    return written


def collect_images(inputs: Sequence[str]) -> list[Path]:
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


def read_mono(path: Path) -> ImageU8:
    """An 8-bit image file as (H, W) grey levels (colour converted); a `DataFileError` for anything else."""
    import cv2

    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise DataFileError(path, "cannot be decoded as an image (corrupt or not an image)")
    if image.dtype != np.uint8:
        raise DataFileError(path, f"is {image.dtype}; mvcap detects 8-bit images, convert it to 8-bit first")
    if image.ndim == 3:
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    return np.asarray(image, dtype=np.uint8)


@dataclass(frozen=True)
class DetectSummary:
    """What `detect_to_csv` did."""

    images: int
    cameras: int
    blobs: int
    merged: int


def detect_to_csv(images: Sequence[Path], config: DetectionConfig, out: Path) -> DetectSummary:
    """Detect the blobs of every image and write one CSV row per blob (`COLUMNS`) to `out`."""
    from mvcap.detection import detect_blobs

    cameras = sorted({p.parent.name for p in images})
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
            blobs = detect_blobs(read_mono(path), cameras.index(path.parent.name), frame, 0, config)
            for i in range(len(blobs)):
                writer.writerow([
                    str(path), path.parent.name, frame,
                    f"{blobs.xy_px[i, 0]:.4f}", f"{blobs.xy_px[i, 1]:.4f}", f"{blobs.area_px[i]:.1f}",
                    f"{blobs.radius_px[i]:.3f}", f"{blobs.roundness[i]:.3f}", f"{blobs.peak[i]:.0f}",
                    int(blobs.merged[i]),
                ])  # fmt: skip
            n_blobs += len(blobs)
            n_merged += int(blobs.merged.sum())
    return DetectSummary(len(images), len(cameras), n_blobs, n_merged)
