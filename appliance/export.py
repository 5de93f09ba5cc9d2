"""Export the fused marker tracks of a recording to C3D, TRC or CSV.

Owns `export_recording` and `fused_arrays`. Points are the fused tracks, labelled by the recording's labels
(or `ID<n>`), in mm in the world frame, one row per frame in frame order. A missing sample is a gap (C3D:
NaN point, residual −1; TRC/CSV: empty cells), never zero; predicted samples (class 3) are gaps unless
`include_predicted`. Not here: reading MCAP records (`appliance.recording`).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from appliance.recording import RecordingReader
from mvcap.errors import ConfigError, DataFileError
from mvcap.messages import MarkerClass

FloatArray = NDArray[np.float64]
ExportFormat = Literal["c3d", "trc", "csv"]
FORMATS: tuple[str, ...] = ("c3d", "trc", "csv")


def fused_arrays(
    src: str | Path, include_predicted: bool = False
) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.int8], list[str], float]:
    """Frames (F,), points (F, n, 3) mm with NaN gaps, classes (F, n), labels (n) and rate (Hz) of a recording."""
    rec = RecordingReader(src)
    frames, points, classes = [], [], []
    labels: list[str] = list(rec.labels)
    for f in rec.fused():
        frames.append(f.frame_index)
        p = f.p_mm.copy()
        if not include_predicted:
            p[f.marker_class == MarkerClass.PREDICTED] = np.nan
        points.append(p)
        classes.append(f.marker_class)
        if not labels:
            labels = list(f.labels)
    if not frames:
        raise DataFileError(rec.path, "has no fused tracks (/fusion/tracks); run `mvcap process` on it first")
    n = points[0].shape[0]
    if len(labels) != n:
        labels = [f"ID{i}" for i in range(n)]
    rate = float(rec.meta.get("rate_hz", 0.0)) or 0.0
    if rate <= 0:
        raise DataFileError(rec.path, "metadata has no rate_hz; cannot set the export frame rate")
    order = np.argsort(frames)
    return (
        np.asarray(frames, dtype=np.int64)[order],
        np.stack(points)[order],
        np.stack(classes)[order],
        labels,
        rate,
    )


def _write_c3d(dst: Path, points: FloatArray, labels: list[str], rate: float, first_frame: int) -> None:
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    data = np.ones((4, points.shape[1], points.shape[0]))
    data[:3] = points.transpose(2, 1, 0)
    missing = ~np.all(np.isfinite(points), axis=2).T  # (n, F)
    data[:, missing] = np.nan
    c["data"]["points"] = data
    residuals = np.where(missing, -1.0, 0.0)[None]
    c["data"]["meta_points"] = {
        "residuals": residuals,
        "camera_masks": np.zeros((7, *missing.shape), dtype=bool),
    }
    c["header"]["points"]["first_frame"] = int(first_frame)
    c.write(str(dst))


def _write_trc(
    dst: Path, frames: NDArray[np.int64], points: FloatArray, labels: list[str], rate: float
) -> None:
    n_frames, n = points.shape[:2]
    head = [
        f"PathFileType\t4\t(X/Y/Z)\t{dst.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:g}\t{rate:g}\t{n_frames}\t{n}\tmm\t{rate:g}\t{int(frames[0]) + 1}\t{n_frames}",
        "Frame#\tTime\t" + "\t\t\t".join(labels) + "\t\t",
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(n)),
        "",
    ]
    lines = []
    for k in range(n_frames):
        cells = ["" if not np.isfinite(v) else f"{v:.3f}" for v in points[k].ravel()]
        lines.append(f"{int(frames[k]) + 1}\t{frames[k] / rate:.6f}\t" + "\t".join(cells))
    dst.write_text("\n".join(head + lines) + "\n")


def _write_csv(
    dst: Path,
    frames: NDArray[np.int64],
    points: FloatArray,
    classes: NDArray[np.int8],
    labels: list[str],
    rate: float,
) -> None:
    cols = (
        ["frame", "time_s"]
        + [f"{lab}_{ax}_mm" for lab in labels for ax in "xyz"]
        + [f"{lab}_class" for lab in labels]
    )
    lines = [",".join(cols)]
    for k in range(points.shape[0]):
        cells = ["" if not np.isfinite(v) else f"{v:.3f}" for v in points[k].ravel()]
        lines.append(
            ",".join([str(int(frames[k])), f"{frames[k] / rate:.6f}", *cells, *map(str, classes[k].tolist())])
        )
    dst.write_text("\n".join(lines) + "\n")


def export_recording(src: str | Path, fmt: str, dst: str | Path, include_predicted: bool = False) -> int:
    """Write the fused tracks of recording `src` to `dst` as `fmt` (c3d, trc or csv). Returns the frame count.

    Frames missing from the recording (gaps in frame numbers) are written as gaps.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    frames, points, classes, labels, rate = fused_arrays(src, include_predicted)
    full = np.arange(frames[0], frames[-1] + 1)
    dense = np.full((full.size, *points.shape[1:]), np.nan)
    dense_cls = np.zeros((full.size, points.shape[1]), dtype=np.int8)
    dense[frames - frames[0]] = points
    dense_cls[frames - frames[0]] = classes
    out = Path(dst)
    if fmt == "c3d":
        _write_c3d(out, dense, labels, rate, int(frames[0]))
    elif fmt == "trc":
        _write_trc(out, full, dense, labels, rate)
    else:
        _write_csv(out, full, dense, dense_cls, labels, rate)
    return int(full.size)
