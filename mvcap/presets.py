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
ROOM_RADIUS_MM = 2500.0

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


def _place(
    kind: PresetName, centre: FloatArray, top_mm: float, radius_mm: float, K: FloatArray, M: FloatArray
) -> list[Camera]:
    """Cameras on a circle of `radius_mm` around `centre` (local frame), 0.3 / 0.9 m above `top_mm`."""
    cams = []
    for i, az in enumerate(_azimuths_deg(kind)):
        a = math.radians(az)
        height = top_mm + (300.0 if i % 2 == 0 else 900.0)
        c_local = np.array([centre[0] + radius_mm * math.cos(a), centre[1] + radius_mm * math.sin(a), height])
        R_l, t_l = look_at(c_local, centre, np.array([0.0, 0.0, 1.0]))
        # world→camera = (local→camera) ∘ (world→local)
        cams.append(Camera(CAMERA_NAMES[i], i, IMAGE_SIZE_PX, K, np.zeros(5), R_l @ M.T, t_l))
    return cams


def make_preset(
    kind: str,
    bbox_min_mm: FloatArray | None = None,
    bbox_max_mm: FloatArray | None = None,
    up_axis: UpAxis = "z",
) -> Rig:
    """Build preset `kind` ('paper' or 'ring'), placed around the box [bbox_min_mm, bbox_max_mm] if given.

    Without a box the capture volume is the paper's: an actor of 1.8 m within about ±1 m of the origin, with the
    cameras on the walls of a 5 m × 5 m room.
    """
    if kind not in PRESETS:
        raise ConfigError(
            f"unknown rig preset {kind!r}; choose one of {', '.join(PRESETS)} or give a rig JSON file"
        )
    M = _LOCAL_TO_WORLD[up_axis]
    default_volume = bbox_min_mm is None or bbox_max_mm is None
    if default_volume:
        lo_l, hi_l = np.array([-1000.0, -1000.0, 0.0]), np.array([1000.0, 1000.0, 1800.0])
    else:
        lo_w, hi_w = np.asarray(bbox_min_mm, dtype=float), np.asarray(bbox_max_mm, dtype=float)
        corners = np.array(
            [[x, y, z] for x in (lo_w[0], hi_w[0]) for y in (lo_w[1], hi_w[1]) for z in (lo_w[2], hi_w[2])]
        )
        local = corners @ M  # world→local is Mᵀ, applied to rows
        lo_l, hi_l = local.min(axis=0), local.max(axis=0)
    centre = (lo_l + hi_l) / 2
    K = np.array(
        [
            [FOCAL_PX, 0.0, IMAGE_SIZE_PX[0] / 2 - 0.5],
            [0.0, FOCAL_PX, IMAGE_SIZE_PX[1] / 2 - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    # The paper's room is 5 m × 5 m: cameras on its walls, 2.5 m from the centre. A given motion pushes them
    # back until every corner of its box (shrunk by 10 %: a body never fills its box's corners) is in every image.
    corners = np.array(
        [[x, y, z] for x in (lo_l[0], hi_l[0]) for y in (lo_l[1], hi_l[1]) for z in (lo_l[2], hi_l[2])]
    )
    radius = ROOM_RADIUS_MM
    while True:
        cams = _place(kind, centre, hi_l[2], radius, K, M)
        if (
            default_volume
            or radius > 100 * ROOM_RADIUS_MM
            or all(
                cam.in_image(cam.project(corners @ M.T)).all() and (cam.depth_mm(corners @ M.T) > 0).all()
                for cam in cams
            )
        ):
            break
        radius *= 1.05
    return Rig(tuple(cams), neighbour_pairs(len(cams)), name=kind, up_axis=up_axis)
