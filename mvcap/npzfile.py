"""Reading NumPy .npz tables from users' files: detections / blob tables (`frame`, `cam`, `xy`) and tracks.

Owns turning every way such a file can be wrong (missing, a folder, empty, cut short, not a zip, pickled objects,
a missing array, a wrong shape) into one `DataFileError` that names the file and the problem. The arrays are
read eagerly, so a corrupt member fails here and not half-way through a run.
NOT here: what the tables mean (`appliance.offline`, `appliance.calibration_inputs`, `appliance.evaluation`).
"""

from __future__ import annotations

import zipfile
import zlib
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import DataFileError

BLOB_TABLE = "frame (N,), cam (N,) and xy (N, 2) arrays"


def load_npz(path: str | Path, what: str) -> dict[str, NDArray[np.generic]]:
    """Every array of the .npz `path` (a `what`, e.g. "detections file"), read now; pickled objects refused."""
    p = Path(path)
    if p.is_dir():
        raise DataFileError(p, f"is a folder; give the {what} (.npz) itself")
    try:
        with p.open("rb") as f:
            magic = f.read(6)
        if magic[:2] != b"PK":  # an .npz is a zip of .npy members
            kind = "is empty" if not magic else "holds a single .npy array" if magic == b"\x93NUMPY" else ""
            raise DataFileError(p, f"{kind or 'is not an .npz file'}; a {what} is an .npz of named arrays")
        with np.load(p, allow_pickle=False) as z:
            return {name: z[name] for name in z.files}
    except DataFileError:
        raise
    except FileNotFoundError as err:
        raise DataFileError(p, f"no such {what}") from err
    except OSError as err:
        raise DataFileError(p, f"cannot read the {what} ({err.strerror or err})") from err
    except (EOFError, ValueError, zipfile.BadZipFile, zlib.error) as err:
        problem = str(err) or type(err).__name__
        raise DataFileError(p, f"is cut short or corrupt ({problem}); copy the {what} again") from err


def blob_table(
    path: str | Path, what: str
) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.float64], dict[str, NDArray[np.generic]]]:
    """(frame (N,), cam (N,), xy (N, 2) px, every array) of a blob table such as multiview's detections_2d.npz."""
    arrays = load_npz(path, what)
    missing = [k for k in ("frame", "cam", "xy") if k not in arrays]
    if missing:
        raise DataFileError(path, f"has no {', '.join(missing)}: a {what} needs {BLOB_TABLE}")
    frame, cam, xy = arrays["frame"], arrays["cam"], arrays["xy"]
    n = frame.shape[0] if frame.ndim == 1 else -1
    if n < 0 or cam.shape != (n,) or xy.shape != (n, 2):
        raise DataFileError(
            path,
            f"has frame {frame.shape}, cam {cam.shape}, xy {xy.shape}: a {what} needs {BLOB_TABLE}",
        )
    try:
        return frame.astype(np.int64), cam.astype(np.int64), xy.astype(np.float64), arrays
    except (TypeError, ValueError) as err:
        raise DataFileError(path, f"frame, cam and xy must be numbers ({err})") from err
