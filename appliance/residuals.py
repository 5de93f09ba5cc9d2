"""The fused markers' residuals in mm, as the QTM RT 3DRes components and the C3D export report them.

Owns `marker_residual_mm`: the tracker's RMS reprojection residual (px, `FusedFrame.residual_px`) carried back
to the marker over the cameras used (`FusedFrame.camera_mask`). NOT here: the residual itself (the fusion mode),
the formats that carry it (`appliance.export`, `appliance.outputs.qtm_rt`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mvcap.geometry import Rig
from mvcap.messages import FusedFrame


def marker_residual_mm(f: FusedFrame, rig: Rig) -> NDArray[np.float64]:
    """Each row's residual in mm (n,): `residual_px · mean(depth_c / f_c)` over the cameras used (a pixel at
    depth d is d / f mm across, so this is the distance from the point to the rays, to first order). 0 for a
    row no camera measured (a prediction); NaN when the mode gives no residual (`paper`) or the row is not
    output."""
    n = len(f)
    if len(f.residual_px) != n or n == 0:
        return np.full(n, np.nan)
    cams = rig.cameras
    R = np.stack([c.R for c in cams])  # (C, 3, 3)
    t = np.stack([c.t_mm for c in cams])  # (C, 3)
    focal_px = np.array([0.5 * (c.K[0, 0] + c.K[1, 1]) for c in cams])
    p = np.nan_to_num(f.p_mm)
    depth_mm = np.einsum("cj,nj->nc", R[:, 2, :], p) + t[:, 2]  # (n, C)
    used = (f.camera_mask[:, None] >> np.arange(len(cams))) & 1 > 0
    mm_per_px = np.where(used, np.abs(depth_mm) / focal_px, 0.0).sum(axis=1) / np.maximum(used.sum(axis=1), 1)
    out = np.where(used.any(axis=1), f.residual_px * mm_per_px, 0.0)
    return np.where(np.isfinite(f.residual_px), out, np.nan)
