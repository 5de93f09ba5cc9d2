"""Scenes with rigid bodies, and their truth 6-DOF poses (issue 14).

Owns the `drone` (alias `figure8`), `twins` and `walk+prop` scenes and `BodyTruth`, each body's true pose per
frame, kept in `Scene.meta["rigid_bodies"]` (read it with `scene_bodies(scene)`) for tests and `mvcap evaluate`:

- `drone` / `figure8`: a 4-marker body flying a figure-eight (lemniscate of Gerono, 1.4 m × 0.9 m, a lap in
  20/3 s, up to ~1 m/s) at 1.1 m, heading along its path and banking into the turns. Scripted events: every
  marker absent for frames 600–659 (a full occlusion of 0.5 s); marker 3 back only at frame 720 (found again
  from 3 markers); marker 1 absent for 1200–1439 (a missing marker) and a stray marker (`ghost`) riding 35 mm
  from where marker 1 sits over 1320–1559 (a ghost next to it, with and without the marker).
- `twins`: two 4-marker bodies of the same layout, `twin_b` 12 % larger than `twin_a` (similar but
  distinguishable: every distance differs by 10 mm or more), on mirrored figure-eights 180 mm apart in height, so
  they cross each other twice a lap; both absent for frames 1045–1079, which ends as they cross.
- `walk+prop`: the `walk` actor (25 markers) carrying a 5-marker prop (330 mm long, 190 mm across) in the right hand, held
  along the forearm; the prop's markers face out from its axis and the body hides them as it does its own.

Marker indices: body markers follow the scene's other markers; their labels are `<body>_<i>`. The truth pose maps
the body frame (`BodyTruth.markers_body_mm`) to the world: p = R(q) · p_body + position; q is (x, y, z, w).
Not here: tracking (`fusion.rigid`), scoring (`appliance.evaluation`), the walk itself (`mvcap.world.actor`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from mvcap.world import Scene, register_scene
from mvcap.world.actor import DURATION_S, MARKER_DIAMETER_MM, WALK_RATE_HZ, actor_scene

if TYPE_CHECKING:  # scipy.spatial costs a capture node a second of start-up: imported where a scene needs it
    from scipy.spatial.transform import Rotation

FloatArray = NDArray[np.float64]

RATE_HZ = 120.0
N_FRAMES = round(DURATION_S * RATE_HZ)
LAP_S = DURATION_S / 3  # the figure-eight's period: 20 s hold whole laps, so the take loops
CENTRE_MM = np.array([0.0, 0.0, 1100.0])
HALF_WIDTH_MM, HALF_DEPTH_MM = 700.0, 450.0
GRAVITY_MM_S2 = 9810.0

# Body layouts (mm, body frame): every pairwise distance differs from every other by ≥ 5 mm and no triangle is
# nearly isosceles, so any 3 markers give the pose (see fusion.rigid.similar_bodies).
DRONE_MM = np.array([[115.0, 8.0, 6.0], [-48.0, 92.0, -4.0], [-70.0, -78.0, 12.0], [12.0, -18.0, 58.0]])
# The prop: 330 mm long with a cross-piece 190 mm across, so its roll is measured about as well as its yaw.
PROP_MM = np.array(
    [[0.0, 0.0, 0.0], [145.0, 84.0, 7.0], [328.0, -14.0, 26.0], [75.0, -95.0, 23.0], [227.0, 52.0, -53.0]]
)
TWIN_SCALE = 1.12
GHOST_OFFSET_MM = np.array([0.0, 0.0, 35.0])  # the drone's ghost, from marker 1 in the body frame


@dataclass(frozen=True, eq=False)
class BodyTruth:
    """One body's truth: its markers' scene columns (K,), their body-frame positions (K, 3) mm, and per frame
    the pose, `position_mm` (F, 3) and `quat_xyzw` (F, 4) (scalar last), body frame → world."""

    name: str
    marker_indices: tuple[int, ...]
    markers_body_mm: FloatArray
    position_mm: FloatArray
    quat_xyzw: FloatArray


def scene_bodies(scene: Scene) -> tuple[BodyTruth, ...]:
    """The rigid bodies of a scene with their truth poses (none for a scene without bodies)."""
    bodies = scene.meta.get("rigid_bodies", ())
    return tuple(b for b in bodies if isinstance(b, BodyTruth)) if isinstance(bodies, tuple) else ()


def _figure_eight(t_s: FloatArray, mirror: float = 1.0, dz_mm: float = 0.0) -> tuple[FloatArray, Rotation]:
    """Positions (F, 3) and attitudes on the lemniscate x = a sin ωt, y = b sin 2ωt: heading along the velocity,
    banked by the lateral acceleration (a coordinated turn), pitched by the forward one."""
    w = 2 * np.pi / LAP_S
    s, c = np.sin(w * t_s), np.cos(w * t_s)
    s2, c2 = np.sin(2 * w * t_s), np.cos(2 * w * t_s)
    p = np.stack([mirror * HALF_WIDTH_MM * s, HALF_DEPTH_MM * s2, np.full_like(s, dz_mm)], axis=1) + CENTRE_MM
    v = np.stack([mirror * HALF_WIDTH_MM * w * c, 2 * HALF_DEPTH_MM * w * c2, np.zeros_like(s)], axis=1)
    a = np.stack(
        [-mirror * HALF_WIDTH_MM * w * w * s, -4 * HALF_DEPTH_MM * w * w * s2, np.zeros_like(s)], axis=1
    )
    speed = np.maximum(np.linalg.norm(v, axis=1), 1e-9)
    fwd = v / speed[:, None]
    left = np.stack([-fwd[:, 1], fwd[:, 0], np.zeros_like(s)], axis=1)
    yaw = np.arctan2(fwd[:, 1], fwd[:, 0])
    roll = -np.arctan2(np.einsum("fi,fi->f", a, left), GRAVITY_MM_S2)
    pitch = np.arctan2(np.einsum("fi,fi->f", a, fwd), GRAVITY_MM_S2)
    from scipy.spatial.transform import Rotation

    return p, Rotation.from_euler("ZYX", np.stack([yaw, pitch, roll], axis=1))


def _place(markers_body_mm: FloatArray, p_mm: FloatArray, rot: Rotation) -> FloatArray:
    """World positions (F, K, 3) of body markers (K, 3) at poses p (F, 3), rot (F)."""
    r = rot.as_matrix()
    return np.asarray(np.einsum("fij,kj->fki", r, markers_body_mm) + p_mm[:, None, :], dtype=np.float64)


def _truth(name: str, first: int, markers: FloatArray, p: FloatArray, rot: Rotation) -> BodyTruth:
    k = markers.shape[0]
    return BodyTruth(name, tuple(range(first, first + k)), markers, p, rot.as_quat())


def drone_scene(arg: str = "", seed: int = 0) -> Scene:
    """`drone` / `figure8`: a 4-marker body on a figure-eight with an occlusion, a missing marker and a ghost."""
    t_s = np.arange(N_FRAMES) / RATE_HZ
    p, rot = _figure_eight(t_s)
    body = _place(DRONE_MM, p, rot)
    ghost = _place(DRONE_MM[1:2] + GHOST_OFFSET_MM, p, rot)
    positions = np.concatenate([body, ghost], axis=1)
    positions[600:660, :4] = np.nan  # full occlusion
    positions[660:720, 3] = np.nan  # back from 3 markers first
    positions[1200:1440, 1] = np.nan  # one marker missing
    ghost_on = np.zeros(N_FRAMES, dtype=bool)
    ghost_on[1320:1560] = True
    positions[~ghost_on, 4] = np.nan
    labels = (*(f"drone_{i}" for i in range(4)), "ghost")
    return Scene(
        name="drone",
        rate_hz=RATE_HZ,
        positions_mm=positions,
        labels=labels,
        marker_diameter_mm=MARKER_DIAMETER_MM,
        up_axis="z",
        meta={
            "source": "rigid bodies",
            "loop": True,
            "rigid_bodies": (_truth("drone", 0, DRONE_MM, p, rot),),
            "events": {
                "absent_all": [600, 660],
                "absent_3": [660, 720],
                "absent_1": [1200, 1440],
                "ghost_near_1": [1320, 1560],
            },
        },
    )


def twins_scene(arg: str = "", seed: int = 0) -> Scene:
    """`twins`: two similar 4-marker bodies (one 12 % larger) crossing on mirrored figure-eights."""
    t_s = np.arange(N_FRAMES) / RATE_HZ
    pa, ra = _figure_eight(t_s)
    pb, rb = _figure_eight(t_s, mirror=-1.0, dz_mm=180.0)
    twin_b = DRONE_MM * TWIN_SCALE
    positions = np.concatenate([_place(DRONE_MM, pa, ra), _place(twin_b, pb, rb)], axis=1)
    positions[1045:1080] = np.nan  # both absent, back as they cross (t = 9 s)
    labels = (*(f"twin_a_{i}" for i in range(4)), *(f"twin_b_{i}" for i in range(4)))
    return Scene(
        name="twins",
        rate_hz=RATE_HZ,
        positions_mm=positions,
        labels=labels,
        marker_diameter_mm=MARKER_DIAMETER_MM,
        up_axis="z",
        meta={
            "source": "rigid bodies",
            "loop": True,
            "rigid_bodies": (_truth("twin_a", 0, DRONE_MM, pa, ra), _truth("twin_b", 4, twin_b, pb, rb)),
            "events": {"absent_all": [1045, 1080]},
        },
    )


def walk_prop_scene(arg: str = "", seed: int = 0, rate_hz: float = WALK_RATE_HZ) -> Scene:
    """`walk+prop`: the walk actor with a 5-marker prop in the right hand, along the forearm (at `rate_hz`)."""
    base = actor_scene("walk+prop", rate_hz, round(DURATION_S * rate_hz))
    assert base.capsules_mm is not None and base.normals is not None
    names = list(base.meta["capsule_names"])  # type: ignore[call-overload]
    forearm = base.capsules_mm[:, names.index("Rforearm")]  # (F, 2, 3): elbow, wrist
    x = forearm[:, 1] - forearm[:, 0]
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    up = np.array([0.0, 0.0, 1.0])
    z = up - np.einsum("fi,i->f", x, up)[:, None] * x
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    y = np.cross(z, x)
    from scipy.spatial.transform import Rotation

    rot = Rotation.from_matrix(np.stack([x, y, z], axis=2))
    origin = forearm[:, 1] + 90.0 * x - 40.0 * z  # in the fist, below the wrist marker
    prop = _place(PROP_MM, origin, rot)
    axis_pt = origin[:, None, :] + np.einsum("fk,fi->fki", prop_along(prop, origin, x), x)
    normals = prop - axis_pt
    normals /= np.maximum(np.linalg.norm(normals, axis=2, keepdims=True), 1e-9)
    n0 = base.n_markers
    return Scene(
        name="walk+prop",
        rate_hz=base.rate_hz,
        positions_mm=np.concatenate([base.positions_mm, prop], axis=1),
        labels=(*base.labels, *(f"prop_{i}" for i in range(PROP_MM.shape[0]))),
        marker_diameter_mm=base.marker_diameter_mm,
        up_axis="z",
        normals=np.concatenate([base.normals, normals], axis=1),
        capsules_mm=base.capsules_mm,
        capsule_radii_mm=base.capsule_radii_mm,
        meta={**base.meta, "rigid_bodies": (_truth("prop", n0, PROP_MM, origin, rot),)},
    )


def prop_along(markers: FloatArray, origin: FloatArray, axis: FloatArray) -> FloatArray:
    """How far along `axis` (F, 3) from `origin` (F, 3) each marker (F, K, 3) lies, (F, K) mm."""
    return np.asarray(np.einsum("fki,fi->fk", markers - origin[:, None, :], axis), dtype=np.float64)


register_scene("drone", drone_scene)
register_scene("figure8", drone_scene)
register_scene("twins", twins_scene)
register_scene("walk+prop", walk_prop_scene, walk_prop_scene)
