"""What the offline calibration reads from disk: blob frame sets (a recording or a blob table), the cameras to
start from, point lists, and the report limits from a config file.

Owns turning the files `mvcap calibrate` names into the solvers' inputs. NOT here: the solvers (`calibration`),
the live calibration session (`appliance.calibration_service`), the command line (`cli.commands.calibrate`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from calibration.report import QualityThresholds
from mvcap.errors import ConfigError, DataFileError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D

FloatArray = NDArray[np.float64]


def report_thresholds(config_path: str | None) -> QualityThresholds:
    """The report limits: the config's `[calibration.thresholds]`, else the defaults."""
    from appliance.config import CalibrationThresholds, load_calibration_config

    limits = load_calibration_config(config_path).thresholds if config_path else CalibrationThresholds()
    return QualityThresholds(**limits.model_dump())


def load_framesets(recording: str | None, blobs: str | None) -> tuple[list[list[Blobs2D]], Rig | None]:
    """(frame sets, the recording's rig or None) from an NPZ blob table `blobs` (frame, cam, xy) if given,
    else from the MCAP `recording`."""
    from calibration.wand import framesets_from_arrays

    if blobs:
        from mvcap.npzfile import blob_table

        frame, cam, xy, _ = blob_table(blobs, "blob table")
        return framesets_from_arrays(frame, cam, xy), None
    if not recording:
        raise ConfigError("give a recording or a blob table")
    from appliance.recording import RecordingReader

    reader = RecordingReader(recording)
    return [b for _, b in reader.blobs_by_frame()], reader.rig()


def cameras_rig(path: str | None, recorded: Rig | None) -> Rig:
    """The rig whose cameras (intrinsics, and poses if used) start a solve: the file `path`, else the one the
    recording holds."""
    from mvcap.rigfile import load_rig

    if path:
        return load_rig(path)
    if recorded is not None:
        return recorded
    raise ConfigError("give --intrinsics RIG (or --init RIG): the cameras' intrinsics are needed")


def read_points(path: str) -> FloatArray:
    """(N, 3) points in mm from a JSON list or a CSV of x,y,z rows."""
    p = Path(path)
    try:
        if p.suffix.lower() == ".json":
            pts = np.asarray(json.loads(p.read_text()), dtype=float)
        else:
            pts = np.loadtxt(p, delimiter=",", ndmin=2, comments="#")
    except (OSError, ValueError) as err:
        raise DataFileError(p, f"not a list of x,y,z points ({err})") from err
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise DataFileError(p, f"expected rows of x,y,z, got shape {pts.shape}")
    points: FloatArray = pts.astype(np.float64)
    return points
