"""Board targets for video calibration: the board file, and corner detection in every frame of a camera's video.

Owns `BoardTarget` (a `BoardSpec` in mm plus its print polarity: `inverted` boards are white on black and are
detected on `255 - grey`), `load_board_file` (caliscope's `charuco.toml` or mvcap's `board.json`),
`CameraSource` / `find_sources` (one camera per video file, or per folder of images), `detect_source` (every
frame → `CameraDetections`: ChArUco by `cv2.aruco.CharucoDetector`, which refines its interpolated corners by
`cornerSubPix`, partial boards kept from `MIN_CORNERS` corners; chessboards by `findChessboardCorners` +
`cornerSubPix`, all corners or none), `read_timestamps` (caliscope's `timestamps.csv` → synchronised frame
numbers), `board_observations` (the detections of all cameras as `calibration.board.BoardObservations`, board
points in mm) and `write_board_csv` (the board CSV `calibrate board` reads).
Not here: intrinsics and the rig solve (`calibration.videos`), the scorer (`calibration.scoring`).
"""

from __future__ import annotations

import csv
import json
import re
import tomllib
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.board import CSV_COLUMNS, BoardObservations
from calibration.boards import SUBPIX_CRITERIA, SUBPIX_WINDOW, BoardSpec
from calibration.report import image_coverage
from mvcap.errors import DataFileError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

MIN_CORNERS = 4  # a partial ChArUco board is kept from this many corners (the counts of the data READMEs)
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
COVERAGE_GRID = (8, 6)  # as the quality report's image coverage
_CM_PER_INCH = 2.54


@dataclass(frozen=True)
class BoardTarget:
    """A board as printed: `spec` (square and marker in mm), `inverted` (white on black), where it came from."""

    spec: BoardSpec
    inverted: bool = False
    source: str = ""

    @property
    def points_mm(self) -> FloatArray:
        """Every corner (P, 3) mm, z = 0, indexed by corner id (ChArUco ids; chessboard row-major order)."""
        if self.spec.pattern == "chessboard":
            return self.spec.object_points()
        return np.asarray(self.spec.charuco_board().getChessboardCorners(), dtype=np.float64).reshape(-1, 3)

    def describe(self) -> str:
        s = self.spec
        kind = (
            f"ChArUco {s.size[0]}x{s.size[1]} squares, {s.dictionary}"
            if s.pattern == "charuco"
            else (f"chessboard {s.size[0]}x{s.size[1]} inner corners")
        )
        return f"{kind}, square {s.square:g} mm" + (", inverted" if self.inverted else "")

    def to_dict(self) -> dict[str, Any]:
        """mvcap's board file (`board.json`)."""
        s = self.spec
        return {
            "pattern": s.pattern,
            "columns": s.size[0],
            "rows": s.size[1],
            "square_mm": s.square,
            "marker_mm": s.marker_size if s.pattern == "charuco" else 0.0,
            "dictionary": s.dictionary,
            "inverted": self.inverted,
        }


def _caliscope_board(data: dict[str, Any], path: Path) -> BoardTarget:
    """caliscope's `charuco.toml`: columns, rows, dictionary, aruco_scale, square_size_override_cm (else the
    board's width / columns, in `units`), inverted."""
    cols, rows = int(data["columns"]), int(data["rows"])
    if data.get("square_size_override_cm"):
        square_mm = 10.0 * float(data["square_size_override_cm"])
    else:
        unit_mm = 10.0 * _CM_PER_INCH if str(data.get("units", "inch")) == "inch" else 10.0
        square_mm = float(data["board_width"]) * unit_mm / cols
    scale = float(data.get("aruco_scale", 0.75))
    spec = BoardSpec("charuco", (cols, rows), square_mm, scale * square_mm, str(data["dictionary"]))
    return BoardTarget(spec, bool(data.get("inverted", False)), str(path))


def _mvcap_board(data: dict[str, Any], path: Path) -> BoardTarget:
    spec = BoardSpec(
        data.get("pattern", "charuco"),
        (int(data["columns"]), int(data["rows"])),
        float(data["square_mm"]),
        float(data.get("marker_mm", 0.0)),
        str(data.get("dictionary", "DICT_4X4_50")),
    )
    return BoardTarget(spec, bool(data.get("inverted", False)), str(path))


def load_board_file(path: str | Path) -> BoardTarget:
    """Read a board file: caliscope's `charuco.toml` or mvcap's JSON (`BoardTarget.to_dict`).

    Raises `DataFileError` naming the file and what is wrong with it.
    """
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError as err:
        raise DataFileError(p, "no such board file") from err
    except (OSError, UnicodeDecodeError) as err:
        raise DataFileError(p, f"cannot be read ({err})") from err
    try:
        if p.suffix.lower() == ".toml":
            table = tomllib.loads(text)
            target = _caliscope_board(table.get("charuco", table), p)
        else:
            target = _mvcap_board(json.loads(text), p)
        if target.spec.pattern == "charuco":
            target.spec.charuco_board()  # checks the dictionary
    except (tomllib.TOMLDecodeError, json.JSONDecodeError) as err:
        raise DataFileError(p, f"not a readable board file ({err})") from err
    except KeyError as err:
        raise DataFileError(p, f"board file lacks the field {err}") from err
    except (TypeError, ValueError, AttributeError, cv2.error) as err:
        raise DataFileError(p, f"not a valid board ({err})") from err
    cols, rows = target.spec.size
    if cols < 2 or rows < 2:
        raise DataFileError(p, f"a board needs at least 2 columns and 2 rows, got {cols}x{rows}")
    return target


class BoardDetector:
    """Finds one board in grey frames. Holds the OpenCV detector so a video is not re-set-up per frame."""

    def __init__(self, target: BoardTarget) -> None:
        self.target = target
        self._charuco = None
        if target.spec.pattern == "charuco":
            self._charuco = cv2.aruco.CharucoDetector(target.spec.charuco_board())

    def detect(self, grey: NDArray[np.uint8]) -> tuple[IntArray, FloatArray] | None:
        """Corner ids (N,) and distorted pixels (N, 2) of the board in `grey`, or None (no board, or fewer than
        `MIN_CORNERS` ChArUco corners)."""
        image = np.ascontiguousarray(255 - grey) if self.target.inverted else grey
        if self._charuco is None:
            found, corners = cv2.findChessboardCorners(image, self.target.spec.size)
            if not found:
                return None
            corners = cv2.cornerSubPix(image, corners, SUBPIX_WINDOW, (-1, -1), SUBPIX_CRITERIA)
            return np.arange(corners.shape[0], dtype=np.int64), np.asarray(corners, np.float64).reshape(-1, 2)
        # detectBoard refines every interpolated corner by cornerSubPix itself, with a window sized from the
        # distance to its neighbours; a second fixed-window pass measured worse on the caliscope videos.
        corners, ids_raw, _, _ = self._charuco.detectBoard(image)
        if ids_raw is None or len(ids_raw) < MIN_CORNERS:
            return None
        return np.asarray(ids_raw, dtype=np.int64).ravel(), np.asarray(corners, dtype=np.float64).reshape(
            -1, 2
        )


@dataclass(frozen=True)
class CameraSource:
    """One camera's footage: a video file or a folder of images (sorted by name; frame = position)."""

    name: str
    camera_id: int
    path: Path

    @property
    def is_video(self) -> bool:
        return self.path.is_file()


def _camera_id(stem: str, fallback: int) -> int:
    digits = re.findall(r"\d+", stem)
    return int(digits[-1]) if digits else fallback


def find_sources(directory: str | Path) -> list[CameraSource]:
    """The cameras in `directory`: each video file (`cam_0.mp4`, ...), else each sub-folder holding images.

    Camera names are the file or folder names without suffix; ids the last number in them (else the order).
    """
    d = Path(directory)
    if not d.is_dir():
        raise DataFileError(d, "no such folder of camera videos")
    videos = sorted(p for p in d.iterdir() if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES)
    paths = videos or sorted(
        p for p in d.iterdir() if p.is_dir() and any(q.suffix.lower() in IMAGE_SUFFIXES for q in p.iterdir())
    )
    if not paths:
        raise DataFileError(
            d, f"holds no camera videos ({', '.join(VIDEO_SUFFIXES)}) and no folders of images"
        )
    sources = [CameraSource(p.stem, _camera_id(p.stem, i), p) for i, p in enumerate(paths)]
    sources.sort(key=lambda s: (s.camera_id, s.name))
    if len({s.camera_id for s in sources}) != len(sources):
        sources = [CameraSource(s.name, i, s.path) for i, s in enumerate(sources)]
    return sources


def iter_frames(source: CameraSource) -> Iterator[tuple[int, NDArray[np.uint8]]]:
    """(frame index, grey image) for every frame of the source, in order."""
    if not source.is_video:
        images = sorted(p for p in source.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
        for i, p in enumerate(images):
            grey = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            if grey is None:
                raise DataFileError(p, "cannot be read as an image")
            yield i, np.asarray(grey, dtype=np.uint8)
        return
    cap = cv2.VideoCapture(str(source.path))
    if not cap.isOpened():
        raise DataFileError(source.path, "cannot be opened as a video (missing codec, or not a video)")
    try:
        index = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                break
            grey = frame if frame.ndim == 2 else cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
            yield index, np.asarray(grey, dtype=np.uint8)
            index += 1
    finally:
        cap.release()
    if index == 0:
        raise DataFileError(source.path, "holds no readable frame (missing codec, or not a video)")


@dataclass(frozen=True, eq=False)
class CameraDetections:
    """One camera's board corners: per corner row its `frame` (N,) index in the footage, corner `ids` (N,) and
    `uv_px` (N, 2) distorted px; `frames_total` frames read, `image_size` (width, height)."""

    source: CameraSource
    frame: IntArray
    ids: IntArray
    uv_px: FloatArray
    frames_total: int
    image_size: tuple[int, int]

    @property
    def board_frames(self) -> int:
        return int(np.unique(self.frame).size)

    def coverage_map(self, grid: tuple[int, int] = COVERAGE_GRID) -> list[list[int]]:
        """Corners per image cell, `grid` (cols, rows), as rows of counts (top row first)."""
        w, h = self.image_size
        counts = np.zeros((grid[1], grid[0]), dtype=np.int64)
        if self.uv_px.size:
            cx = np.clip((self.uv_px[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
            cy = np.clip((self.uv_px[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
            np.add.at(counts, (cy, cx), 1)
        return [[int(v) for v in row] for row in counts]

    def summary(self) -> dict[str, Any]:
        return {
            "source": str(self.source.path),
            "frames": self.frames_total,
            "frames_with_board": self.board_frames,
            "corners": int(self.ids.size),
            "image_coverage": image_coverage(self.uv_px, self.image_size, COVERAGE_GRID),
            "coverage_map": self.coverage_map(),
        }


def frame_count(source: CameraSource) -> int:
    """Frames in the source as its container states them (0 if unknown), for progress only."""
    if not source.is_video:
        return sum(1 for p in source.path.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)
    cap = cv2.VideoCapture(str(source.path))
    try:
        return max(0, int(cap.get(cv2.CAP_PROP_FRAME_COUNT))) if cap.isOpened() else 0
    finally:
        cap.release()


def detect_source(
    source: CameraSource, target: BoardTarget, progress: Callable[[int, int], None] | None = None
) -> CameraDetections:
    """Detect the board in every frame of `source`; `progress(frames read, boards found)` every 25 frames."""
    detector = BoardDetector(target)
    frames: list[IntArray] = []
    ids: list[IntArray] = []
    uvs: list[FloatArray] = []
    size = (0, 0)
    n = found = 0
    for n, (index, grey) in enumerate(iter_frames(source), start=1):
        if size == (0, 0):
            size = (int(grey.shape[1]), int(grey.shape[0]))
        elif (int(grey.shape[1]), int(grey.shape[0])) != size:
            raise DataFileError(
                source.path,
                f"frame {index} is {grey.shape[1]}x{grey.shape[0]}, the first was {size[0]}x{size[1]}",
            )
        hit = detector.detect(grey)
        if hit is not None:
            found += 1
            frames.append(np.full(hit[0].size, index, dtype=np.int64))
            ids.append(hit[0])
            uvs.append(hit[1])
        if progress is not None and n % 25 == 0:
            progress(n, found)
    if n == 0:
        raise DataFileError(source.path, "holds no images")
    cat_i = np.concatenate(frames) if frames else np.zeros(0, np.int64)
    return CameraDetections(
        source,
        cat_i,
        np.concatenate(ids) if ids else np.zeros(0, np.int64),
        np.concatenate(uvs) if uvs else np.zeros((0, 2)),
        n,
        size,
    )


def read_timestamps(path: str | Path) -> dict[tuple[int, int], int]:
    """caliscope's `timestamps.csv` (sync_index, cam_id, frame_index[, frame_time]) → {(cam_id, frame number
    in the footage): sync_index}: frames of different cameras with one sync index were taken together.

    `frame_index` counts from the start of the camera's stream, not of the saved video (caliscope's session
    lists frames 26–136 for 111-frame videos), so the k-th frame of a video is its camera's k-th listed frame.
    """
    p = Path(path)
    try:
        with p.open(newline="") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as err:
        raise DataFileError(p, f"cannot be read ({err})") from err
    need = ("sync_index", "cam_id", "frame_index")
    if not rows or any(k not in rows[0] for k in need):
        raise DataFileError(p, f"needs a header with columns {','.join(need)}")
    per_cam: dict[int, list[tuple[int, int]]] = {}
    for n, r in enumerate(rows, start=2):
        try:
            per_cam.setdefault(int(r["cam_id"]), []).append((int(r["frame_index"]), int(r["sync_index"])))
        except ValueError as err:
            raise DataFileError(p, f"line {n}: {err}") from err
    return {(cam, k): sync for cam, rows_c in per_cam.items() for k, (_, sync) in enumerate(sorted(rows_c))}


def board_observations(
    detections: Sequence[CameraDetections],
    target: BoardTarget,
    sync: dict[tuple[int, int], int] | None = None,
) -> BoardObservations:
    """All cameras' corners as board observations: `frame` = the sync index (the frame index without `sync`;
    frames missing from `sync` are dropped), `camera` = position in `detections`, board points in mm."""
    frame, cam, point, uv = [], [], [], []
    for ci, det in enumerate(detections):
        f = det.frame
        keep = np.ones(f.size, dtype=bool)
        if sync is not None:
            mapped = np.array([sync.get((det.source.camera_id, int(i)), -1) for i in f], dtype=np.int64)
            keep = mapped >= 0
            f = mapped
        frame.append(f[keep])
        cam.append(np.full(int(keep.sum()), ci, dtype=np.int64))
        point.append(det.ids[keep])
        uv.append(det.uv_px[keep])
    return BoardObservations(
        np.concatenate(frame),
        np.concatenate(cam),
        np.concatenate(point),
        np.concatenate(uv),
        target.points_mm,
    )


def write_board_csv(path: str | Path, obs: BoardObservations, camera_names: Sequence[str]) -> None:
    """The observations as the board CSV (`calibration.board.read_board_csv`; `calibrate board --observations`)."""
    with Path(path).open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for f, c, p, (x, y) in zip(obs.frame, obs.camera, obs.point, obs.uv_px, strict=True):
            bx, by, bz = obs.board_points[p]
            w.writerow(
                [int(f), camera_names[c], int(p), f"{x:.4f}", f"{y:.4f}", f"{bx:g}", f"{by:g}", f"{bz:g}"]
            )
