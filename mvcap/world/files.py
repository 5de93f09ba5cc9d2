"""Scenes replayed from real motion-capture files: `c3d:PATH` (read with ezc3d) and `trc:PATH`.

Owns reading marker trajectories from C3D and TRC into a `Scene`, keeping the file's own coordinates (converted
to mm from POINT:UNITS / the TRC Units field), labels, rate and up axis (C3D POINT:Y_SCREEN, else Z). Missing
samples (NaN, exact zeros, or a negative residual) become NaN. A file holding fewer frames than its header
declares (C3D header block, TRC NumFrames: cut short by a copy or a crash) is refused, not replayed in part. The
body for occlusion is estimated from the markers (`mvcap.world.visibility.estimate_body`). Not here: writing these formats (`appliance.export`).
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import Any, Literal

import numpy as np

from mvcap.errors import DataFileError
from mvcap.world import FloatArray, Scene, register_scene
from mvcap.world.visibility import estimate_body

_UNIT_TO_MM = {"mm": 1.0, "cm": 10.0, "m": 1000.0, "millimeters": 1.0, "meters": 1000.0, "in": 25.4}
DEFAULT_DIAMETER_MM = 25.0  # files do not store the marker size; render them like the paper's 25 mm markers


def _unit_scale(path: Path, unit: str) -> float:
    key = unit.strip().lower()
    if key not in _UNIT_TO_MM:
        raise DataFileError(path, f"unknown point units {unit!r}; expected one of {', '.join(_UNIT_TO_MM)}")
    return _UNIT_TO_MM[key]


def _existing(path_text: str, kind: str) -> Path:
    if not path_text:
        raise DataFileError(path_text or ".", f"a {kind} scene needs a path: use {kind}:PATH")
    path = Path(path_text).expanduser()
    if not path.is_file():
        raise DataFileError(path, f"no such {kind.upper()} file")
    return path


def _param(params: Any, group: str, name: str) -> list[Any] | None:
    try:
        return list(params[group][name]["value"])
    except (KeyError, TypeError):
        return None


def _c3d_up_axis(params: Any) -> str:
    y_screen = _param(params, "POINT", "Y_SCREEN")
    if y_screen and isinstance(y_screen[0], str):
        axis = y_screen[0].strip().lstrip("+-").lower()
        if axis in ("x", "y", "z"):
            return axis
    return "z"


def _c3d_labels(params: Any, n: int) -> tuple[str, ...]:
    labels = (_param(params, "POINT", "LABELS") or []) + (_param(params, "POINT", "LABELS2") or [])
    names = [str(s).strip() for s in labels[:n]]
    names += [f"M{i:02d}" for i in range(len(names), n)]
    return tuple(names)


def _c3d_declared_frames(path: Path) -> int | None:
    """The frame count the C3D header block declares (words 4-5: first and last frame, 1-based), read raw:
    ezc3d rewrites its own copy of the header to the frames it managed to read. None when saturated (65535,
    long files keep the count elsewhere) or unreadable."""
    with path.open("rb") as f:
        head = f.read(512)
        f.seek(max(head[0] - 1, 0) * 512 + 3 if head else 0)
        processor = f.read(1)
    if len(head) < 10:
        return None
    order: Literal["big", "little"] = (
        "big" if processor == b"\x56" else "little"
    )  # type 86 (MIPS): big-endian
    first, last = (int.from_bytes(head[i : i + 2], order) for i in (6, 8))
    return last - first + 1 if 0 < first <= last < 0xFFFF else None


def open_c3d(path: Path) -> Any:
    """Read a C3D file with ezc3d; a file holding fewer frames than its header declares (cut short by a copy or
    a crash) is refused rather than replayed in part."""
    import ezc3d

    try:
        c3d = ezc3d.c3d(str(path))
        declared = _c3d_declared_frames(path)
    except Exception as err:  # ezc3d raises plain RuntimeError/ValueError for any malformed file
        raise DataFileError(path, f"cannot be read as C3D ({err})") from err
    read = int(np.shape(c3d["data"]["points"])[-1]) if np.ndim(c3d["data"]["points"]) == 3 else 0
    if declared is not None and read < declared:
        raise DataFileError(
            path, f"is truncated: it holds {read} of the {declared} frames its header declares; copy it again"
        )
    return c3d


def read_c3d(path_text: str) -> Scene:
    """A C3D file as a scene: positions (F, M, 3) mm in the file's frame, NaN where the sample is missing."""
    path = _existing(path_text, "c3d")
    c3d = open_c3d(path)
    params = c3d["parameters"]
    points = np.asarray(c3d["data"]["points"], dtype=np.float64)  # (4, M, F)
    if points.ndim != 3 or points.shape[1] == 0 or points.shape[2] == 0:
        raise DataFileError(path, "has no 3D points (POINT:USED is 0)")
    xyz = np.transpose(points[:3], (2, 1, 0)).copy()  # (F, M, 3)
    missing = ~np.all(np.isfinite(xyz), axis=2) | np.all(xyz == 0.0, axis=2)
    residuals = c3d["data"].get("meta_points", {}).get("residuals")
    if residuals is not None:
        missing |= np.asarray(residuals, dtype=np.float64)[0].T < 0
    units = (_param(params, "POINT", "UNITS") or ["mm"])[0]
    xyz *= _unit_scale(path, str(units))
    xyz[missing] = np.nan
    rate = (_param(params, "POINT", "RATE") or [math.nan])[0]
    if not (isinstance(rate, int | float) and rate > 0):
        raise DataFileError(path, f"POINT:RATE is {rate!r}; expected a positive frame rate")
    return _scene(
        f"c3d:{path}", path, float(rate), xyz, _c3d_labels(params, xyz.shape[1]), _c3d_up_axis(params)
    )


def _trc_header(path: Path, lines: list[str]) -> tuple[dict[str, str], list[str]]:
    if len(lines) < 5 or not lines[0].startswith("PathFileType"):
        raise DataFileError(path, "is not a TRC file (first line must start with 'PathFileType')")
    keys = lines[1].rstrip("\r\n").split("\t")
    values = lines[2].rstrip("\r\n").split("\t")
    header = {k.strip(): v.strip() for k, v in zip(keys, values, strict=False)}
    names = [n.strip() for n in lines[3].rstrip("\r\n").split("\t")[2:] if n.strip()]
    return header, names


def read_trc(path_text: str) -> Scene:
    """A TRC file (OpenSim / Cortex tab-separated) as a scene; empty cells are missing samples."""
    path = _existing(path_text, "trc")
    try:
        lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    except OSError as err:
        raise DataFileError(path, f"cannot be read ({err.strerror})") from err
    header, names = _trc_header(path, lines)
    try:
        rate = float(header.get("DataRate") or header["CameraRate"])
    except (KeyError, ValueError) as err:
        raise DataFileError(path, "header has no numeric DataRate") from err
    scale = _unit_scale(path, header.get("Units", "mm"))
    rows = [ln.split("\t") for ln in lines[5:] if ln.strip()]
    n = len(names)
    xyz = np.full((len(rows), n, 3), np.nan)
    for f, cells in enumerate(rows):
        try:
            vals = [float(c) if c.strip() else math.nan for c in cells[2 : 2 + 3 * n]]
        except ValueError as err:
            raise DataFileError(path, f"data row {f + 1}: {err}") from err
        vals += [math.nan] * (3 * n - len(vals))
        xyz[f] = np.reshape(vals, (n, 3))
    if xyz.shape[0] == 0:
        raise DataFileError(path, "has no data rows")
    declared = header.get("NumFrames", "")
    if declared.isdigit() and len(rows) < int(declared):
        raise DataFileError(
            path,
            f"is truncated: it holds {len(rows)} of the {declared} frames its header declares (NumFrames)",
        )
    xyz[np.all(xyz == 0.0, axis=2)] = np.nan
    return _scene(f"trc:{path}", path, rate, xyz * scale, tuple(names), "z")


def _scene(name: str, path: Path, rate_hz: float, xyz: FloatArray, labels: tuple[str, ...], up: str) -> Scene:
    if not np.isfinite(xyz).any():
        raise DataFileError(path, "has no present marker samples (every sample is a gap)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames with every marker missing
        axis, radius, normals = estimate_body(xyz, up)
    present = float(np.all(np.isfinite(xyz), axis=2).mean())
    return Scene(
        name=name,
        rate_hz=rate_hz,
        positions_mm=xyz,
        labels=labels,
        marker_diameter_mm=DEFAULT_DIAMETER_MM,
        up_axis=up,
        normals=normals,
        body_axis_mm=axis,
        body_radius_mm=radius,
        meta={"source": str(path), "present_share": present, "loop": False},
    )


register_scene("c3d", lambda arg, seed: read_c3d(arg))
register_scene("trc", lambda arg, seed: read_trc(arg))
