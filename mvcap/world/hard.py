"""Scenes that reproduce the hard classes of identity (issue 12): a dense cluster, fast limbs, long occlusion.

Owns the `dense`, `fast` and `occlusion` scenes, each the procedural actor of `mvcap.world.actor` changed in one
way, so that a failure is one class's:

- `dense`: 51 markers of 25 mm: the actor's 25 and 26 more, each 26–30 mm from one of them (centre to centre,
  so blobs touch or merge in some views), fixed in that marker's segment frame (its normal and the body's up).
- `fast[:FACTOR]`: the walk played FACTOR (default 2.5) times faster and sampled at 360 Hz: the feet reach
  ~14 m/s, ~40 mm a frame; the wrists ~5 m/s.
- `occlusion[:MAX_FRAMES]`: the walk at 120 Hz with ten markers absent (truth NaN, as if lying on the floor)
  for 100 to MAX_FRAMES (default 578) frames each, starting between frames 40 and 130; they come back where
  their segment took them.

Not here: the actor itself (`mvcap.world.actor`), visibility (`mvcap.world.visibility`), pixels.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError
from mvcap.world import Scene, register_scene
from mvcap.world.actor import MARKER_DIAMETER_MM, WALK_RATE_HZ, actor_scene

FloatArray = NDArray[np.float64]

DENSE_EXTRA = 26  # markers added next to the actor's 25: 51 in all
DENSE_GAP_MM = (26.0, 30.0)  # centre distance of each added marker to its neighbour
FAST_RATE_HZ = 360.0
FAST_FACTOR = 2.5
OCCLUDED = ("LWRA", "RWRA", "LELB", "T10", "SACR", "LHEE", "RHEE", "LKNE", "RANK", "C7")
OCCLUSION_MAX_FRAMES = 578


def _float_arg(name: str, arg: str, default: float) -> float:
    if not arg:
        return default
    try:
        value = float(arg)
    except ValueError as err:
        raise ConfigError(f"scene {name}:{arg}: the argument must be a number") from err
    if value <= 0:
        raise ConfigError(f"scene {name}:{arg}: the argument must be positive")
    return value


def dense_scene(arg: str = "", seed: int = 0) -> Scene:
    """`dense`: the walk with 51 markers, 26 of them 26–30 mm from a neighbour (blobs touch or merge)."""
    base = actor_scene("dense", WALK_RATE_HZ, round(20.0 * WALK_RATE_HZ))
    assert base.normals is not None
    p, nrm = base.positions_mm, base.normals
    up = np.array([0.0, 0.0, 1.0])
    extra_p, extra_n, labels = [], [], list(base.labels)
    for k in range(DENSE_EXTRA):
        m = k % base.n_markers
        gap = DENSE_GAP_MM[0] + (DENSE_GAP_MM[1] - DENSE_GAP_MM[0]) * k / (DENSE_EXTRA - 1)
        # Along the surface: perpendicular to the normal, turned about it by a fixed angle per marker (so the
        # pair is side by side or one above the other), and a second one on the 26th on the other side.
        side = np.cross(nrm[:, m], up)
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-9)
        along = np.cross(side, nrm[:, m])
        a = np.radians(37.0 * m) + (np.pi if k >= base.n_markers else 0.0)
        offset = np.cos(a) * side + np.sin(a) * along
        extra_p.append(p[:, m] + gap * offset)
        extra_n.append(nrm[:, m])
        labels.append(f"{base.labels[m]}_{'b' if k >= base.n_markers else 'a'}")
    positions = np.concatenate([p, np.stack(extra_p, axis=1)], axis=1)
    normals = np.concatenate([nrm, np.stack(extra_n, axis=1)], axis=1)
    return Scene(
        name="dense",
        rate_hz=base.rate_hz,
        positions_mm=positions,
        labels=tuple(labels),
        marker_diameter_mm=MARKER_DIAMETER_MM,
        up_axis="z",
        normals=normals,
        capsules_mm=base.capsules_mm,
        capsule_radii_mm=base.capsule_radii_mm,
        meta={**base.meta, "loop": True, "class": "dense cluster"},
    )


def fast_scene(arg: str = "", seed: int = 0) -> Scene:
    """`fast[:FACTOR]`: the walk FACTOR times faster at 360 Hz (feet ~14 m/s, ~40 mm a frame at 2.5)."""
    factor = _float_arg("fast", arg, FAST_FACTOR)
    rate = FAST_RATE_HZ / factor  # sample the walk's clock at this rate, play it at 360 Hz
    base = actor_scene("fast", rate, round(20.0 * rate))
    return Scene(
        name="fast",
        rate_hz=FAST_RATE_HZ,
        positions_mm=base.positions_mm,
        labels=base.labels,
        marker_diameter_mm=base.marker_diameter_mm,
        up_axis="z",
        normals=base.normals,
        capsules_mm=base.capsules_mm,
        capsule_radii_mm=base.capsule_radii_mm,
        meta={**base.meta, "loop": True, "class": "fast", "speed_factor": factor},
    )


def occlusion_scene(arg: str = "", seed: int = 0) -> Scene:
    """`occlusion[:MAX_FRAMES]`: the walk with ten markers absent for 100..MAX_FRAMES frames each."""
    longest = round(_float_arg("occlusion", arg, OCCLUSION_MAX_FRAMES))
    base = actor_scene("occlusion", WALK_RATE_HZ, round(20.0 * WALK_RATE_HZ))
    p = base.positions_mm.copy()
    hidden: list[list[int]] = []
    for k, label in enumerate(OCCLUDED):
        m = base.labels.index(label)
        start = 40 + 10 * k
        length = 100 + round((longest - 100) * ((k * 7) % len(OCCLUDED)) / (len(OCCLUDED) - 1))
        p[start : start + length, m] = np.nan
        hidden.append([m, start, start + length])
    return Scene(
        name="occlusion",
        rate_hz=base.rate_hz,
        positions_mm=p,
        labels=base.labels,
        marker_diameter_mm=base.marker_diameter_mm,
        up_axis="z",
        normals=base.normals,
        capsules_mm=base.capsules_mm,
        capsule_radii_mm=base.capsule_radii_mm,
        meta={**base.meta, "loop": False, "class": "long occlusion", "absent": hidden},
    )


register_scene("dense", dense_scene)
register_scene("fast", fast_scene)
register_scene("occlusion", occlusion_scene)
