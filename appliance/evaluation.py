"""Scoring a recording against truth: truth read from a scene, a C3D file or a tracks_3d.npz, lined up by frame.

Owns reading truth files into (F, M, 3) mm with NaN gaps (`load_truth`) and `evaluate_recording`: truth frame i
is compared with the recording's frame_index i (simulate and process keep the source's frame numbers).
NOT here: the metrics themselves (`fusion.scoring`), the command line (`cli.commands.evaluate`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from fusion.scoring import Score
from mvcap.errors import DataFileError

FloatArray = NDArray[np.float64]


def load_truth(spec: str, seed: int = 0) -> FloatArray:
    """Truth positions (F, M, 3) in mm, NaN = absent, indexed by frame number, from `scene:NAME`, a .c3d or a
    tracks .npz (`xyz_mm`, or `xyz` in metres as multiview's tracks_3d.npz)."""
    if spec.startswith("scene:"):
        from mvcap.world import get_scene

        positions: FloatArray = get_scene(spec[len("scene:") :], seed).positions_mm
        return positions
    path = Path(spec)
    if not path.is_file():
        raise DataFileError(path, "no such truth file (give scene:NAME, a .c3d or a tracks_3d.npz)")
    if path.suffix.lower() == ".c3d":
        from mvcap.world.files import open_c3d

        pts = np.asarray(open_c3d(path)["data"]["points"][:3], dtype=np.float64).transpose(2, 1, 0)
        pts[np.all(pts == 0, axis=2)] = np.nan
        return pts
    from mvcap.npzfile import load_npz

    d = load_npz(path, "tracks file")
    key, scale = ("xyz_mm", 1.0) if "xyz_mm" in d else ("xyz", 1000.0)  # multiview tracks_3d.npz is in metres
    if key not in d or d[key].ndim != 3 or d[key].shape[2] != 3:
        got = f"{key} {d[key].shape}" if key in d else f"only {', '.join(sorted(d)) or 'no arrays'}"
        raise DataFileError(path, f"has {got}: a tracks file needs xyz (F, M, 3) in metres or xyz_mm in mm")
    try:
        xyz_mm: FloatArray = d[key].astype(np.float64) * scale
    except (TypeError, ValueError) as err:
        raise DataFileError(path, f"{key} must be numbers ({err})") from err
    return xyz_mm


def evaluate_recording(
    recording: str | Path,
    truth_spec: str,
    gate_mm: float = 30.0,
    include_predicted: bool = True,
    cut_jumps_mm: float = 0.0,
) -> Score:
    """Score the fused tracks of `recording` against the truth `truth_spec` (see `load_truth`; a scene is
    generated with the recording's seed). `cut_jumps_mm` > 0: a truth label is cut into separate identities
    wherever it jumps farther in one frame (`fusion.scoring.cut_jumps`)."""
    from appliance.export import fused_arrays
    from appliance.recording import RecordingReader
    from fusion.scoring import cut_jumps, score_tracks
    from mvcap.messages import MarkerClass

    frames, points, classes, _labels, _rate = fused_arrays(recording, include_predicted=include_predicted)
    seed = int(RecordingReader(recording).meta.get("seed", 0))
    truth = load_truth(truth_spec, seed)
    inside = (frames >= 0) & (frames < truth.shape[0])
    if not inside.any():
        raise DataFileError(
            Path(recording), f"no frame of the recording lies within the truth's {truth.shape[0]} frames"
        )
    return score_tracks(
        points[inside],
        cut_jumps(truth[frames[inside]], cut_jumps_mm),
        classes[inside] == MarkerClass.PREDICTED,
        gate_mm=gate_mm,
    )
