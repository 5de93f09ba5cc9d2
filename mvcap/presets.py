"""Rig presets: the paper's 8-camera arc and an 8-camera ring, optionally placed around a motion.

`paper`: 8 cameras of 752×480 in front of the actor in a 5 m × 5 m room (paper §IV), grouped as the neighbouring
pairs (a,b), (c,d), (e,f), (g,h). `ring`: 8 cameras evenly around the volume, same pairing.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np

from mvcap.errors import ConfigError
from mvcap.geometry import Camera, FloatArray, Rig, UpAxis, look_at, neighbour_pairs

PresetName = Literal["paper", "ring"]
PRESETS: tuple[PresetName, ...] = ("paper", "ring")

IMAGE_SIZE_PX = (752, 480)
FOCAL_PX = 500.0  # 74° × 51° field of view at 752×480
CAMERA_NAMES = "abcdefgh"

# Local frame of a preset is Z up; this maps it onto a world whose up axis is x, y or z (det +1).
_LOCAL_TO_WORLD: dict[str, FloatArray] = {
    "z": np.eye(3),
    "y": np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]]),
    "x": np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]),
}


def _azimuths_deg(kind: PresetName) -> list[float]:
    if kind == "paper":
        # Four pairs spread over a 150° arc in front of the actor (who faces +y); 12° within a pair.
        centres = [30.0, 70.0, 110.0, 150.0]
        return [c + s for c in centres for s in (-6.0, 6.0)]
    return [i * 45.0 for i in range(8)]


def make_preset(
    kind: str,
    bbox_min_mm: FloatArray | None = None,
    bbox_max_mm: FloatArray | None = None,
    up_axis: UpAxis = "z",
) -> Rig:
    """Build preset `kind` ('paper' or 'ring'), placed around the box [bbox_min_mm, bbox_max_mm] if given.

    Without a box the capture volume is the paper's: an actor of 1.8 m within ±1.2 m of the origin.
    """
    if kind not in PRESETS:
        raise ConfigError(
            f"unknown rig preset {kind!r}; choose one of {', '.join(PRESETS)} or give a rig JSON file"
        )
    M = _LOCAL_TO_WORLD[up_axis]
    if bbox_min_mm is None or bbox_max_mm is None:
        lo_l, hi_l = np.array([-1200.0, -1200.0, 0.0]), np.array([1200.0, 1200.0, 1800.0])
    else:
        lo_w, hi_w = np.asarray(bbox_min_mm, dtype=float), np.asarray(bbox_max_mm, dtype=float)
        corners = np.array(
            [[x, y, z] for x in (lo_w[0], hi_w[0]) for y in (lo_w[1], hi_w[1]) for z in (lo_w[2], hi_w[2])]
        )
        local = corners @ M  # world→local is Mᵀ, applied to rows
        lo_l, hi_l = local.min(axis=0), local.max(axis=0)
    centre = (lo_l + hi_l) / 2
    half = (hi_l - lo_l) / 2
    half_fov_v = math.atan(IMAGE_SIZE_PX[1] / 2 / FOCAL_PX)
    # Bounding sphere of the volume must fit the vertical field of view with a 15 % margin.
    sphere_r = float(np.linalg.norm(half))
    radius = max(2500.0, sphere_r / (0.85 * math.sin(half_fov_v)))
    K = np.array(
        [
            [FOCAL_PX, 0.0, IMAGE_SIZE_PX[0] / 2 - 0.5],
            [0.0, FOCAL_PX, IMAGE_SIZE_PX[1] / 2 - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    cams = []
    top = hi_l[2]
    for i, az in enumerate(_azimuths_deg(kind)):
        a = math.radians(az)
        height = top + (300.0 if i % 2 == 0 else 900.0)
        c_local = np.array([centre[0] + radius * math.cos(a), centre[1] + radius * math.sin(a), height])
        R_l, t_l = look_at(c_local, centre, np.array([0.0, 0.0, 1.0]))
        # world→camera = (local→camera) ∘ (world→local)
        R = R_l @ M.T
        cams.append(Camera(CAMERA_NAMES[i], i, IMAGE_SIZE_PX, K, np.zeros(5), R, t_l))
    return Rig(tuple(cams), neighbour_pairs(len(cams)), name=kind, up_axis=up_axis)
