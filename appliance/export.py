"""Export the fused marker tracks of a recording to C3D, TRC or CSV.

Owns `export_recording` and `fused_arrays`. Points are the fused tracks, labelled by the recording's labels
(or `ID<n>`), in mm in the world frame, one row per frame in frame order. A missing sample is a gap (C3D:
NaN point, residual −1; TRC/CSV: empty cells), never zero; predicted samples (class 3) are gaps unless
`include_predicted`. C3D residuals are in the point units (mm, `appliance.residuals.marker_residual_mm`), each
point's fourth word laid out as the C3D standard says (below). Not here: reading MCAP records
(`appliance.recording`).
"""

from __future__ import annotations

import csv
import struct
from pathlib import Path
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from appliance.recording import RecordingReader
from appliance.residuals import marker_residual_mm
from mvcap.errors import ConfigError, DataFileError
from mvcap.messages import MarkerClass

FloatArray = NDArray[np.float64]
ExportFormat = Literal["c3d", "trc", "csv"]
FORMATS: tuple[str, ...] = ("c3d", "trc", "csv")
_RESIDUAL_UNIT_MM = 0.05  # |POINT:SCALE|: a C3D residual is a whole number (1 … 255) of it, so ≤ 12.75 mm
_C3D_CAMERAS = 7  # the camera mask's bits


def fused_arrays(
    src: str | Path, include_predicted: bool = False
) -> tuple[NDArray[np.int64], FloatArray, NDArray[np.int8], list[str], float]:
    """Frames (F,), points (F, n, 3) mm with NaN gaps, classes (F, n), labels (n) and rate (Hz) of a recording."""
    t = fused_table(src, include_predicted)
    return t.frames, t.points, t.classes, t.labels, t.rate


class FusedTable(NamedTuple):
    """A recording's fused tracks as dense arrays, one column per marker ID (ids (n,), in ID order), frame
    order: points (F, n, 3) mm, classes (F, n), residual_px (F, n) (> 0 measured, 0 predicted, NaN gap or not
    given), camera_mask (F, n) (0 = not given), residual_mm (F, n) (`marker_residual_mm` with the recording's
    rig; NaN without one)."""

    frames: NDArray[np.int64]
    points: FloatArray
    classes: NDArray[np.int8]
    labels: list[str]
    rate: float
    ids: NDArray[np.int64]
    residual_px: FloatArray
    camera_mask: NDArray[np.int64]
    residual_mm: FloatArray


def fused_table(src: str | Path, include_predicted: bool = False) -> FusedTable:
    """Every fused frame of `src` laid out by marker ID: frames whose rows vary in number (n unknown) line up."""
    rec = RecordingReader(src)
    rig = rec.rig()
    fused = list(rec.fused())
    if not fused:
        raise DataFileError(rec.path, "has no fused tracks (/fusion/tracks); run `mvcap process` on it first")
    ids = np.unique(np.concatenate([f.ids for f in fused])).astype(np.int64)
    col = {int(i): k for k, i in enumerate(ids.tolist())}
    n, n_f = ids.size, len(fused)
    points = np.full((n_f, n, 3), np.nan)
    classes = np.zeros((n_f, n), dtype=np.int8)
    residual = np.full((n_f, n), np.nan)
    mask = np.zeros((n_f, n), dtype=np.int64)
    residual_mm = np.full((n_f, n), np.nan)
    names: dict[int, str] = {}
    for r, f in enumerate(fused):
        c = np.array([col[int(i)] for i in f.ids.tolist()], dtype=np.int64)
        p = f.p_mm.copy()
        if not include_predicted:
            p[f.marker_class == MarkerClass.PREDICTED] = np.nan
        points[r, c], classes[r, c] = p, f.marker_class
        if len(f.residual_px) == len(f):
            residual[r, c] = f.residual_px
            mask[r, c] = f.camera_mask
            if rig is not None:
                residual_mm[r, c] = marker_residual_mm(f, rig)
        for i, name in zip(f.ids.tolist(), f.labels, strict=False):
            if names.get(int(i), "ID").startswith("ID"):  # a marker-set label, once given, names the ID
                names[int(i)] = name
    labels: list[str] = list(rec.labels)
    if len(labels) != n:
        labels = [names.get(int(i), f"ID{i}") for i in ids.tolist()]
    rate = float(rec.meta.get("rate_hz", 0.0)) or 0.0
    if rate <= 0:
        raise DataFileError(rec.path, "metadata has no rate_hz; cannot set the export frame rate")
    frames = np.array([f.frame_index for f in fused], dtype=np.int64)
    order = np.argsort(frames, kind="stable")
    return FusedTable(
        frames[order], points[order], classes[order], labels, rate, ids, residual[order], mask[order],
        residual_mm[order],
    )  # fmt: skip


def _write_c3d(
    dst: Path,
    points: FloatArray,
    labels: list[str],
    rate: float,
    first_frame: int,
    classes: NDArray[np.int8] | None = None,
    residual_mm: FloatArray | None = None,
    camera_mask: NDArray[np.int64] | None = None,
) -> None:
    """Points (F, n, 3) mm as a float C3D (ezc3d writes it), then each point's fourth word per the standard."""
    import ezc3d

    c = ezc3d.c3d()
    c["parameters"]["POINT"]["RATE"]["value"] = [rate]
    c["parameters"]["POINT"]["LABELS"]["value"] = labels
    c["parameters"]["POINT"]["UNITS"]["value"] = ["mm"]
    c["parameters"]["POINT"]["SCALE"]["value"] = [-_RESIDUAL_UNIT_MM]  # float points; residuals in its units
    data = np.ones((4, points.shape[1], points.shape[0]))
    data[:3] = points.transpose(2, 1, 0)
    missing = ~np.all(np.isfinite(points), axis=2).T  # (n, F)
    data[:, missing] = np.nan
    c["data"]["points"] = data
    c["header"]["points"]["first_frame"] = int(first_frame)
    c.write(str(dst))
    _match_header_scale(dst, float(c["parameters"]["POINT"]["SCALE"]["value"][0]))
    _write_point_words(dst, c3d_point_words(points, classes, residual_mm, camera_mask))


def c3d_point_words(
    points: FloatArray,
    classes: NDArray[np.int8] | None,
    residual_mm: FloatArray | None,
    camera_mask: NDArray[np.int64] | None,
) -> NDArray[np.float32]:
    """The fourth word of every point (F, n), as the C3D standard lays it out (C3D.org, "3D point data"): an
    int16 whose low byte is the residual / |POINT:SCALE| and whose high byte bits 0-6 say which cameras
    1-7 saw the point, stored in a float file as that integer's float value; < 0 (−1) = invalid (a gap).
    Here: a measured point carries its residual in mm (at least one unit, at most 255: 12.75 mm) and the first
    7 rig cameras that measured it; 0 = a computed point (a prediction, or a measured one whose residual the
    fusion mode does not give: the standard's "interpolated / computed"); −1 = a gap."""
    gap = ~np.all(np.isfinite(points), axis=2)
    words = np.zeros(gap.shape, dtype=np.float32)
    if residual_mm is not None and classes is not None and camera_mask is not None:
        measured = (classes != MarkerClass.PREDICTED) & np.isfinite(residual_mm) & ~gap
        units = np.clip(np.rint(np.nan_to_num(residual_mm) / _RESIDUAL_UNIT_MM), 1, 255).astype(np.int64)
        cameras = camera_mask & ((1 << _C3D_CAMERAS) - 1)
        words = np.where(measured, (cameras << 8) | units, 0).astype(np.float32)
    return np.where(gap, np.float32(-1.0), words)


def _write_point_words(dst: Path, words: NDArray[np.float32]) -> None:
    """Overwrite the fourth float of every point in the data section of the float, Intel-order, point-only C3D
    that ezc3d wrote (ezc3d 1.7 swaps the residual and camera bytes of float files: pyomeca/ezc3d#386)."""
    with open(dst, "r+b") as fh:
        header = fh.read(512)
        n_points, n_analog, first, last, _gap, _scale, start_block = struct.unpack_from("<HHHHHfH", header, 2)
        n_frames = last - first + 1
        if n_analog or n_points != words.shape[1] or n_frames != words.shape[0]:
            raise DataFileError(dst, "the C3D written has an unexpected layout; cannot set its residuals")
        fh.seek((start_block - 1) * 512)
        block = (
            np.frombuffer(fh.read(n_frames * n_points * 16), dtype="<f4")
            .reshape(n_frames, n_points, 4)
            .copy()
        )
        block[:, :, 3] = words
        fh.seek((start_block - 1) * 512)
        fh.write(block.tobytes())


def _match_header_scale(dst: Path, scale: float) -> None:
    """Write POINT:SCALE into the C3D header's scale factor (words 7-8, bytes 12-15, Intel float), which ezc3d
    leaves at −1: readers that check the two agree (the pure-Python `c3d` package) refuse the file otherwise."""
    with open(dst, "r+b") as fh:
        fh.seek(12)
        fh.write(struct.pack("<f", scale))


def _write_trc(
    dst: Path, frames: NDArray[np.int64], points: FloatArray, labels: list[str], rate: float
) -> None:
    """TRC as OpenSim's own writer (`TRCFileAdapter`) lays it out: every header and data line ends with a tab,
    so a row whose last marker is a gap (three empty cells) still has every column for OpenSim's reader."""
    n_frames, n = points.shape[:2]
    head = [
        f"PathFileType\t4\t(X/Y/Z)\t{dst.name}",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        f"{rate:g}\t{rate:g}\t{n_frames}\t{n}\tmm\t{rate:g}\t{int(frames[0]) + 1}\t{n_frames}",
        "Frame#\tTime\t" + "".join(f"{label}\t\t\t" for label in labels),
        "\t\t" + "".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}\t" for i in range(n)),
        "",
    ]
    lines = []
    for k in range(n_frames):
        cells = "".join(("" if not np.isfinite(v) else f"{v:.3f}") + "\t" for v in points[k].ravel())
        lines.append(f"{int(frames[k]) + 1}\t{frames[k] / rate:.6f}\t{cells}")
    dst.write_text("\n".join(head + lines) + "\n")


def _write_csv(
    dst: Path,
    frames: NDArray[np.int64],
    points: FloatArray,
    classes: NDArray[np.int8],
    labels: list[str],
    rate: float,
) -> None:
    """One row per frame through the `csv` module (labels with commas or quotes are quoted); gaps are empty."""
    cols = (
        ["frame", "time_s"]
        + [f"{lab}_{ax}_mm" for lab in labels for ax in "xyz"]
        + [f"{lab}_class" for lab in labels]
    )
    with open(dst, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(cols)
        for k in range(points.shape[0]):
            cells = ["" if not np.isfinite(v) else f"{v:.3f}" for v in points[k].ravel()]
            w.writerow(
                [str(int(frames[k])), f"{frames[k] / rate:.6f}", *cells, *map(str, classes[k].tolist())]
            )


def _up_rotation(src_up: str, dst_up: str) -> FloatArray:
    """The proper rotation (3, 3) taking a frame whose up axis is `src_up` to one whose up axis is `dst_up`
    (each of x, y, z): Z-up → Y-up is (x, y, z) → (x, z, −y), OpenSim's convention for a Z-up lab."""
    to_z = {
        "z": np.eye(3),
        "y": np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]]),  # inverse of z → y
        "x": np.array([[0.0, 1, 0], [0, 0, 1], [1, 0, 0]]),  # (x, y, z) → (y, z, x): the old x becomes z
    }
    for axis in (src_up, dst_up):
        if axis not in to_z:
            raise ConfigError(f"unknown up axis {axis!r}; choose x, y or z")
    return np.asarray(to_z[dst_up].T @ to_z[src_up], dtype=np.float64)


def export_recording(
    src: str | Path, fmt: str, dst: str | Path, include_predicted: bool = False, up: str | None = None
) -> int:
    """Write the fused tracks of recording `src` to `dst` as `fmt` (c3d, trc or csv). Returns the frame count.

    Frames missing from the recording (gaps in frame numbers) are written as gaps. `up` (x, y or z) rotates
    the points so that axis is up (the recording's rig says which axis is up now; unset = keep it), e.g.
    "y" for OpenSim's Y-up models.
    """
    if fmt not in FORMATS:
        raise ConfigError(f"unknown export format {fmt!r}; choose one of {', '.join(FORMATS)}")
    t = fused_table(src, include_predicted)
    frames, points, classes, labels, rate = t.frames, t.points, t.classes, t.labels, t.rate
    full = np.arange(frames[0], frames[-1] + 1)
    dense = np.full((full.size, *points.shape[1:]), np.nan)
    dense_cls = np.zeros((full.size, points.shape[1]), dtype=np.int8)
    dense_res = np.full((full.size, points.shape[1]), np.nan)  # mm
    dense_mask = np.zeros((full.size, points.shape[1]), dtype=np.int64)
    dense[frames - frames[0]] = points
    if up is not None:
        rig = RecordingReader(src).rig()
        dense = dense @ _up_rotation(str(rig.up_axis) if rig is not None else "z", up).T
    dense_cls[frames - frames[0]] = classes
    dense_res[frames - frames[0]] = t.residual_mm
    dense_mask[frames - frames[0]] = t.camera_mask
    out = Path(dst)
    if out.is_dir() or not out.parent.is_dir():
        problem = "is a folder" if out.is_dir() else f"folder {out.parent} does not exist"
        raise DataFileError(out, f"cannot export here: {problem}; give a file path such as take.{fmt}")
    try:
        if fmt == "c3d":
            _write_c3d(out, dense, labels, rate, int(frames[0]), dense_cls, dense_res, dense_mask)
        elif fmt == "trc":
            _write_trc(out, full, dense, labels, rate)
        else:
            _write_csv(out, full, dense, dense_cls, labels, rate)
    except OSError as err:
        raise DataFileError(out, f"cannot write the export ({err.strerror or err})") from err
    if not out.is_file():  # ezc3d does not report a failed write
        raise DataFileError(out, "the export could not be written; check that the folder is writable")
    return int(full.size)


BODY_COLUMNS = ("x_mm", "y_mm", "z_mm", "qx", "qy", "qz", "qw", "rms_mm", "markers", "status")


def export_bodies_csv(src: str | Path, dst: str | Path, include_predicted: bool = False) -> int:
    """Write the rigid-body poses of `src` (`/rigid_body/<name>`) to a CSV: one row per frame, per body the
    position of its origin (mm), its quaternion (x, y, z, w, scalar last), the RMS marker residual (mm), the
    number of markers used and the status (measured, predicted, lost). A pose not measured is a gap unless
    `include_predicted` (then predicted poses are written, with an empty residual). Returns the frame count."""
    rec = RecordingReader(src)
    by_frame: dict[int, dict[str, object]] = {}
    names: list[str] = []
    for pose in rec.bodies():
        if pose.name not in names:
            names.append(pose.name)
        by_frame.setdefault(pose.frame_index, {})[pose.name] = pose
    if not by_frame:
        raise DataFileError(
            rec.path, "has no rigid-body poses (/rigid_body/<name>); define bodies and retrack"
        )
    rate = float(rec.meta.get("rate_hz", 0.0)) or 0.0
    if rate <= 0:
        raise DataFileError(rec.path, "metadata has no rate_hz; cannot set the export times")
    frames = sorted(by_frame)
    out = Path(dst)
    if out.is_dir() or not out.parent.is_dir():
        problem = "is a folder" if out.is_dir() else f"folder {out.parent} does not exist"
        raise DataFileError(out, f"cannot export here: {problem}; give a file path such as bodies.csv")
    try:
        with open(out, "w", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh, lineterminator="\n")
            w.writerow(["frame", "time_s", *(f"{n}_{c}" for n in names for c in BODY_COLUMNS)])
            for f in range(frames[0], frames[-1] + 1):
                row = [str(f), f"{f / rate:.6f}"]
                for n in names:
                    row += _body_cells(by_frame.get(f, {}).get(n), include_predicted)
                w.writerow(row)
    except OSError as err:
        raise DataFileError(out, f"cannot write the export ({err.strerror or err})") from err
    return frames[-1] - frames[0] + 1


def _body_cells(pose: object, include_predicted: bool) -> list[str]:
    from mvcap.messages import BodyStatus, RigidBodyPose

    if not isinstance(pose, RigidBodyPose):
        return [""] * len(BODY_COLUMNS)
    status = pose.status.name.lower()
    shown = pose.status == BodyStatus.MEASURED or (include_predicted and pose.status == BodyStatus.PREDICTED)
    if not shown:
        return [""] * (len(BODY_COLUMNS) - 1) + [status]
    pos = [f"{v:.3f}" for v in pose.p_mm.tolist()]
    quat = [f"{v:.6f}" for v in pose.q_xyzw.tolist()]
    rms = f"{pose.rms_mm:.4f}" if np.isfinite(pose.rms_mm) else ""
    return [*pos, *quat, rms, str(pose.marker_ids.size), status]
