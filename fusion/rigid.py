"""Rigid bodies (6 DOF): their definition from ≥ 3 markers, and tracking their pose from the fused markers.

Owns `RigidBodyDefinition` (marker geometry in the body frame, mm), `define_body` (the body frame from marker
positions), `similar_bodies` (the definition-time warning), `RigidBodyTracker` (a pose per body per frame from a
`FusedFrame`) and the small SE(3) kernels it needs (rotation vector exp/log, quaternion); the Kabsch fit is
`mvcap.geometry`'s (`kabsch`, `proper_rotation`).
NOT here: where definitions are stored (`appliance.config`, `appliance.rigid_service`), the fusion of markers
(`fusion.tracker`), messages (`mvcap.messages.RigidBodyPose`), scoring against truth (`appliance.evaluation`).

**Body frame** (`define_body`): origin at the markers' centroid, or at one chosen marker; z normal to the plane of
the first three markers, (m1 − m0) × (m2 − m0); x from the centroid towards marker 0, made orthogonal to z;
y = z × x. So a body defined twice from the same markers in the same order has the same frame.

**Tracking**, every frame (`RigidBodyTracker.step`), over the fused markers that are measured this frame (NaN
rows and predicted rows are ignored):

1. *Gated* (a body tracked or coasting): the SE(3) filter predicts the pose; each body marker takes the nearest
   unused fused marker within the gate (`gate_mm`, widened while coasting); the matches must agree with the
   body's pairwise distances (within `distance_tol_mm`; the marker breaking most distances is dropped until they
   do, so a ghost next to a marker or a wrong neighbour is cut out); ≥ 3 left → Kabsch fit; one marker far worse
   than the others is then dropped. The clean case (every marker matched, RMS ≤ `FAST_ACCEPT` × the tolerance)
   runs for all tracked bodies at once: one distance matrix and one batched SVD per frame set; compiled, with
   the filter's correction of those bodies, once `mvcap.kernels` is loaded (`rigid_gate`, `rigid_correct`; the
   NumPy code here is their reference, the same poses to 1e-14 mm). The usual frame set (every body tracked
   and in this clean case, on points of its own) is one compiled call from the fused rows to the filtered poses
   (`kernels.rigid_track`, on the filter state kept in arrays, `_TrackStore`); any other takes the way above.
2. *Search* (no track, or the gate failed): correspondences from the geometry alone. For each triangle of the
   body, every triple of unused fused markers whose three distances match its sides (within `distance_tol_mm`)
   is a hypothesis; its Kabsch pose is scored by how many body markers then land within `inlier_mm` of a fused
   marker (then by the RMS): RANSAC over the triangles, exhaustive because they are few. The best is refitted
   on its inliers. So a body is found again from any 3 of its markers after a full occlusion.
3. A fit whose RMS residual exceeds `max_rms_mm` is refused. Markers one body took are not offered to the next.
4. *Weighted*: the matches kept are refitted with each fused marker weighted by how well its cameras agree on
   it, w = 1 / (`RESIDUAL_FLOOR_PX`² + r²) with r its RMS reprojection residual (`FusedFrame.residual_px`),
   when the weights differ by more than `WEIGHT_SPREAD` (a marker whose blobs merge with a neighbour's in some
   views sits a few mm off with a residual ten times the others'; it then barely moves the pose). A marker
   triangulated from only 2 or 3 cameras (`FusedFrame.camera_mask`) is weighted as if r were at least
   `TWO_VIEW_PX` or `THREE_VIEW_PX`: with 2 views a bias along the epipolar line shows no residual at all (the
   prop held against the walker: its 2-view markers 0.56 mm median, 1.7 mm RMS off, against 0.08 mm for 8).

**Filter**: constant velocity on SE(3), an α-β filter on position and on rotation: predict p + v·dt and
exp(ω·dt)·R; correct with the position residual and the rotation-vector residual log(R_meas · R_predᵀ).
The position reported when measured is the fit itself (no filter lag). The rotation reported is the filter's, with
a scalar Kalman gain per fit (`_rotation_gain`): `alpha_rotation` for a fit on every marker, less for a fit whose
markers hold the rotation less well (3 of 4, a thin triangle: R ∝ tr(J⁻¹) of their lever arms), so the one
marker missing does not make the rotation jitter; the filter also gives velocity and prediction.

**Two similar bodies never swap**, for two reasons. While tracked, each body only takes markers inside its own
prediction gate (a few mm), and the tracked bodies go first, so a neighbour's markers are not on offer. When a
body is searched for, a hypothesis made of only 3 markers whose triangle is also (within 2 × `distance_tol_mm`)
a triangle of another body, or another triangle of itself, is accepted only inside the body's own prediction
gate, never to re-acquire it: the body's unique distance signature (its triangles that no other body has) is
what finds it again. `similar_bodies` warns at definition time when two bodies' sorted pairwise-distance
signatures agree within 2 × `distance_tol_mm` (then no measured distance can tell them apart).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvcap import kernels
from mvcap.errors import ConfigError
from mvcap.geometry import kabsch, proper_rotation
from mvcap.messages import BodyStatus, FusedFrame, MarkerClass, RigidBodyPose

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

DEFAULT_DISTANCE_TOL_MM = 2.0
MAX_MARKERS = 12  # per body: the search tries every triangle (220 at 12) and the warning every subset
SIMILARITY_FACTOR = 2.0  # bodies (or triangles) closer than this × distance_tol_mm are "too alike"
# A gated fit with an RMS below this × distance_tol_mm is taken without checking its pairwise distances: one
# marker off by e moves the RMS of a 4-marker fit by ~0.43 e, so every marker is then within ~tol of its place.
FAST_ACCEPT = 0.25
TRIM_MM, TRIM_FACTOR = 1.0, 3.0  # a marker whose residual exceeds both (mm, × the others' median) is dropped
RESIDUAL_FLOOR_PX = 0.05  # a marker's weight is 1 / (floor² + residual²); good mock markers: ~0.03 px
# A marker triangulated from 2 views has 1 degree of freedom of residual (3 views: 3): a blob biased along the
# epipolar line (a neighbour's merged with it, a partly hidden disc) moves it mm with next to no residual. Such a
# marker is weighted as if its residual were at least this (px); ~2,000× (3 views ~100×) below a clean one.
TWO_VIEW_PX, THREE_VIEW_PX = 2.5, 0.6
WEIGHT_SPREAD = 2.0  # refit weighted only when the matched markers' weights differ by more than this factor
_NAN3 = np.full(3, np.nan)
_NAN4 = np.full(4, np.nan)
_EMPTY = np.zeros(0, dtype=np.int64)
_EMPTY_F = np.zeros(0)
_PREDICTED = int(MarkerClass.PREDICTED)


# --- SE(3) kernels ---------------------------------------------------------------------------------------------


def rotvec_exp(w: FloatArray | Sequence[float]) -> FloatArray:
    """Rotation matrix (3, 3) of the rotation vector `w` (3,) rad (Rodrigues), in Python floats (3 values)."""
    x, y, z = (float(v) for v in w)
    th2 = x * x + y * y + z * z
    if th2 < 1e-18:
        a, b = 1.0, 0.5
    else:
        th = math.sqrt(th2)
        a, b = math.sin(th) / th, (1.0 - math.cos(th)) / th2
    return np.array(
        [
            [1 - b * (y * y + z * z), -a * z + b * x * y, a * y + b * x * z],
            [a * z + b * x * y, 1 - b * (x * x + z * z), -a * x + b * y * z],
            [-a * y + b * x * z, a * x + b * y * z, 1 - b * (x * x + y * y)],
        ]
    )


def rotvec_log(r: FloatArray) -> FloatArray:
    """Rotation vector (3,) rad of the rotation matrix `r` (3, 3); angles up to π."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r.tolist()
    c = min(1.0, max(-1.0, (r00 + r11 + r22 - 1.0) / 2.0))
    th = math.acos(c)
    vx, vy, vz = r21 - r12, r02 - r20, r10 - r01
    if th < 1e-7:
        return np.array([vx / 2.0, vy / 2.0, vz / 2.0])
    if math.pi - th < 1e-4:  # near π: the axis from the symmetric part
        axis = np.sqrt(np.maximum((np.diag(r) + 1.0) / 2.0, 0.0))
        i = int(np.argmax(axis))
        others = [j for j in range(3) if j != i]
        axis[others] = (r[i] + r[:, i])[others] / (4 * axis[i])
        if (vx, vy, vz)[i] < 0:
            axis = -axis
        return np.asarray(th * axis / np.linalg.norm(axis), dtype=np.float64)
    k = th / (2.0 * math.sin(th))
    return np.array([vx * k, vy * k, vz * k])


def quat_from_matrix(r: FloatArray) -> FloatArray:
    """Unit quaternion (x, y, z, w), w ≥ 0, of rotation matrix `r` (3, 3) (Shepperd's method)."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = r.tolist()
    tr = r00 + r11 + r22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        x, y, z, w = (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s, s / 4
        n = math.sqrt(x * x + y * y + z * z + w * w)
        return np.array([x / n, y / n, z / n, w / n])
    else:
        i = int(np.argmax(np.diag(r)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + r[i, i] - r[j, j] - r[k, k], 1e-300))
        q = np.zeros(4)
        q[i] = s / 4
        q[j] = (r[j, i] + r[i, j]) / s
        q[k] = (r[k, i] + r[i, k]) / s
        q[3] = (r[k, j] - r[j, k]) / s
    q /= np.linalg.norm(q)
    return q if q[3] >= 0 else -q


def matrix_from_quat(q: FloatArray) -> FloatArray:
    """Rotation matrix (3, 3) of the quaternion (x, y, z, w) (normalised here)."""
    x, y, z, w = (float(v) for v in q / np.linalg.norm(q))
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def _rotation_variance(body_mm: FloatArray) -> float:
    """tr(J⁻¹) of markers (K, 3), J = Σ (|b|² I − b bᵀ), b about their centroid: a rigid fit's rotation variance
    per unit marker variance (rad² / mm²), summed over the three axes; large for few, close or collinear
    markers."""
    b = body_mm - body_mm.mean(axis=0)
    j = float(np.einsum("ki,ki->", b, b)) * np.eye(3) - b.T @ b
    w = np.linalg.eigvalsh(j)
    return float(np.sum(1.0 / np.maximum(w, 1e-6)))


def _pairwise(p: FloatArray) -> FloatArray:
    d = p[:, None, :] - p[None, :, :]
    return np.asarray(np.sqrt(np.einsum("ijk,ijk->ij", d, d)), dtype=np.float64)


# --- definitions -----------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RigidBodyDefinition:
    """A rigid body: `markers_mm` (K, 3), K ≥ 3, its markers in the body frame; `marker_labels` (K,) their names
    (may be empty); `origin` how the frame was placed ("centroid" or "marker:<i>", see the module docstring)."""

    name: str
    markers_mm: FloatArray
    marker_labels: tuple[str, ...] = ()
    origin: str = "centroid"

    def __post_init__(self) -> None:
        m = np.asarray(self.markers_mm, dtype=np.float64)
        if m.ndim != 2 or m.shape[1] != 3 or m.shape[0] < 3 or not np.all(np.isfinite(m)):
            raise ConfigError(f"rigid body {self.name!r}: needs 3 or more finite marker positions (K, 3), mm")
        if m.shape[0] > MAX_MARKERS:
            raise ConfigError(
                f"rigid body {self.name!r}: {m.shape[0]} markers, at most {MAX_MARKERS}; pick fewer (a smaller sphere)"
            )
        if not self.name or len(self.name) > 64 or not all(c.isalnum() or c in "-_." for c in self.name):
            raise ConfigError(
                f"rigid body {self.name!r}: a name is 1–64 letters, digits, '-', '_' or '.' (it names a channel)"
            )
        if self.marker_labels and len(self.marker_labels) != m.shape[0]:
            raise ConfigError(
                f"rigid body {self.name!r}: {len(self.marker_labels)} labels for {m.shape[0]} markers"
            )
        object.__setattr__(self, "markers_mm", m)

    @property
    def n_markers(self) -> int:
        return int(self.markers_mm.shape[0])

    def signature_mm(self) -> FloatArray:
        """Sorted pairwise distances (K(K−1)/2,), mm: the body's shape, whatever the marker order."""
        d = _pairwise(self.markers_mm)
        return np.sort(d[np.triu_indices(self.n_markers, 1)])

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "markers_mm": np.round(self.markers_mm, 4).tolist(),
            "marker_labels": list(self.marker_labels),
            "origin": self.origin,
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RigidBodyDefinition:
        try:
            return cls(
                str(d["name"]),
                np.asarray(d["markers_mm"], dtype=np.float64),
                tuple(str(s) for s in d.get("marker_labels", ())),
                str(d.get("origin", "centroid")),
            )
        except (KeyError, TypeError, ValueError) as err:
            if isinstance(err, ConfigError):
                raise
            raise ConfigError(
                f"rigid body definition: needs name and markers_mm [[x, y, z], ...] ({err})"
            ) from err


def body_frame(points_mm: FloatArray, origin_marker: int | None = None) -> tuple[FloatArray, FloatArray]:
    """The body frame of markers (K, 3) world mm (module docstring): rotation R (3, 3), columns x y z in the
    world, and origin (3,). Raises `ConfigError` when the first three markers are (nearly) in a line."""
    p = np.asarray(points_mm, dtype=np.float64)
    centroid = p.mean(axis=0)
    z = np.cross(p[1] - p[0], p[2] - p[0])
    span = max(float(np.linalg.norm(p[1] - p[0]) * np.linalg.norm(p[2] - p[0])), 1e-12)
    if float(np.linalg.norm(z)) < 0.05 * span:  # sin of the angle at marker 0 below ~3°
        raise ConfigError(
            "rigid body: its first three markers are nearly in a line; list another marker third"
        )
    z /= np.linalg.norm(z)
    x = p[0] - centroid
    x -= (x @ z) * z
    if float(np.linalg.norm(x)) < 1e-6:  # marker 0 above the centroid: x along marker 0 → marker 1
        x = p[1] - p[0]
        x -= (x @ z) * z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    if origin_marker is None:
        origin = centroid
    elif 0 <= origin_marker < p.shape[0]:
        origin = p[origin_marker]
    else:
        raise ConfigError(f"rigid body: origin marker {origin_marker} is not one of its {p.shape[0]} markers")
    return np.stack([x, y, z], axis=1), origin


def define_body(
    name: str,
    points_mm: FloatArray,
    marker_labels: Sequence[str] = (),
    origin_marker: int | None = None,
) -> RigidBodyDefinition:
    """A body from its markers' world positions (K, 3) mm, K ≥ 3, in this order (the frame depends on it)."""
    p = np.asarray(points_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[0] < 3 or p.shape[1] != 3 or not np.all(np.isfinite(p)):
        raise ConfigError(f"rigid body {name!r}: needs 3 or more measured markers, got {p.shape[0]}")
    d = _pairwise(p)[np.triu_indices(p.shape[0], 1)]
    if float(d.min()) < 1.0:
        raise ConfigError(
            f"rigid body {name!r}: two of its markers are less than 1 mm apart (the same marker?)"
        )
    r, origin = body_frame(p, origin_marker)
    local = (p - origin) @ r
    where = "centroid" if origin_marker is None else f"marker:{origin_marker}"
    return RigidBodyDefinition(name, local, tuple(marker_labels), where)


def _triangles(b: RigidBodyDefinition) -> tuple[IntArray, FloatArray]:
    """Every triangle (T, 3) of marker indices (a, b, c) and its sides (T, 3): |ab|, |bc|, |ac|, mm."""
    tri = np.array(list(itertools.combinations(range(b.n_markers), 3)), dtype=np.int64)
    d = _pairwise(b.markers_mm)
    sides = np.stack([d[tri[:, 0], tri[:, 1]], d[tri[:, 1], tri[:, 2]], d[tri[:, 0], tri[:, 2]]], axis=1)
    return tri, sides


def similar_bodies(
    bodies: Sequence[RigidBodyDefinition], distance_tol_mm: float = DEFAULT_DISTANCE_TOL_MM
) -> list[str]:
    """Warnings for bodies too alike to tell apart by their geometry, and for a body whose own triangles are.

    Two bodies are too alike when one's sorted pairwise-distance signature matches the other's (or a subset of
    the other's markers' signature, when it has more) within `SIMILARITY_FACTOR` × `distance_tol_mm`: the
    tracker matches a distance within `distance_tol_mm`, so closer signatures can match either body. Bodies
    that only share a triangle are noted too: from those 3 markers alone they are told apart by the
    prediction gate only (never re-acquired from them)."""
    lim = SIMILARITY_FACTOR * distance_tol_mm
    out: list[str] = []
    for a, b in itertools.combinations(bodies, 2):
        small, big = (a, b) if a.n_markers <= b.n_markers else (b, a)
        sig = small.signature_mm()
        worst = math.inf
        for subset in itertools.combinations(range(big.n_markers), small.n_markers):
            sub = RigidBodyDefinition(big.name, big.markers_mm[list(subset)])
            worst = min(worst, float(np.max(np.abs(sub.signature_mm() - sig))))
        if worst < lim:
            out.append(
                f"rigid bodies {a.name!r} and {b.name!r} are too alike: their marker distances agree within "
                f"{worst:.1f} mm (< {lim:.1f} mm = {SIMILARITY_FACTOR:g} × the {distance_tol_mm:g} mm distance "
                "tolerance), so they can swap after an occlusion; move a marker of one by 10 mm or more"
            )
        elif _shared_triangles(a, b, lim):
            out.append(
                f"rigid bodies {a.name!r} and {b.name!r} share a triangle of markers (within {lim:.1f} mm): when "
                "only those 3 markers are seen, each is followed by its prediction and not found again from them"
            )
    for b in bodies:
        if _self_ambiguous(b, lim).any():
            out.append(
                f"rigid body {b.name!r} has two triangles of markers alike within {lim:.1f} mm (a symmetric "
                "layout): from those 3 markers alone its orientation is ambiguous; make its distances all differ"
            )
    return out


def _sorted_sides(sides: FloatArray) -> FloatArray:
    return np.sort(sides, axis=1)


def _shared_triangles(a: RigidBodyDefinition, b: RigidBodyDefinition, lim: float) -> bool:
    sa = _sorted_sides(_triangles(a)[1])
    sb = _sorted_sides(_triangles(b)[1])
    return bool(np.any(np.max(np.abs(sa[:, None] - sb[None]), axis=2) < lim))


def _self_ambiguous(b: RigidBodyDefinition, lim: float) -> NDArray[np.bool_]:
    """Per triangle (T,): alike another triangle of the same body, or isosceles (two ways to lay it on)."""
    s = _sorted_sides(_triangles(b)[1])
    close = np.max(np.abs(s[:, None] - s[None]), axis=2) < lim
    np.fill_diagonal(close, False)
    iso = (np.diff(s, axis=1) < lim).any(axis=1)
    return np.asarray(close.any(axis=1) | iso, dtype=np.bool_)


# --- tracking --------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class RigidTrackerOptions:
    """Tolerances of `RigidBodyTracker` (mm unless named otherwise).

    `distance_tol_mm`: a measured distance between two markers matches the body's within this (fused markers
    are good to ~0.3 mm; markers wobble on their posts). `inlier_mm`: a body marker is found when a fused marker
    lies this close to where the pose puts it. `gate_mm`: the prediction gate of a tracked body, widened by
    `gate_growth_mm` per frame coasted, up to `max_gate_mm`. `max_rms_mm`: a fit with a larger RMS residual is
    refused. `max_coast_frames`: frames a body is predicted without markers before it is lost (then only the
    search finds it). `alpha`, `beta`: the α-β gains of the SE(3) filter. `alpha_rotation`: its rotation gain for
    a fit on every marker (1: the fit's rotation as measured), the gain of a fit on fewer following from it.
    """

    distance_tol_mm: float = DEFAULT_DISTANCE_TOL_MM
    inlier_mm: float = 3.0
    gate_mm: float = 10.0
    gate_growth_mm: float = 5.0
    max_gate_mm: float = 60.0
    max_rms_mm: float = 2.0
    max_coast_frames: int = 30
    alpha: float = 0.8
    beta: float = 0.3
    alpha_rotation: float = 0.85


class _TrackStore:
    """Every body's SE(3) filter state in arrays, row b for body b (what the compiled step updates in place,
    `mvcap.kernels.rigid_track`): position `p` (B, 3) mm, rotation `r` (B, 3, 3), velocity `v` (B, 3) mm/s and
    angular velocity `w` (B, 3) rad/s in the world frame, and `ints` (B, 5): alive (a track), frames coasted
    since the last fit, updates, t_ns and frame index of the last fit."""

    ALIVE, COAST, UPDATES, T_NS, FRAME = range(5)

    def __init__(self, n: int) -> None:
        self.p = np.zeros((n, 3))
        self.r = np.tile(np.eye(3), (n, 1, 1))
        self.v = np.zeros((n, 3))
        self.w = np.zeros((n, 3))
        self.ints = np.zeros((n, 5), dtype=np.int64)

    def arrays(self) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray]:
        return self.p, self.r, self.v, self.w, self.ints

    def track(self, b: int) -> _Track | None:
        return _Track(self, b) if self.ints[b, self.ALIVE] else None

    def start(self, b: int, p: FloatArray, r: FloatArray) -> _Track:
        """A new track of body b at pose p, R: at rest, never coasted, one update."""
        self.p[b], self.r[b], self.v[b], self.w[b] = p, r, 0.0, 0.0
        self.ints[b] = (1, 0, 1, 0, 0)
        return _Track(self, b)

    def drop(self, b: int) -> None:
        self.ints[b, self.ALIVE] = 0

    def copy_row(self, other: _TrackStore, b_other: int, b: int) -> None:
        self.p[b], self.r[b], self.v[b], self.w[b] = (
            other.p[b_other],
            other.r[b_other],
            other.v[b_other],
            other.w[b_other],
        )
        self.ints[b] = other.ints[b_other]


class _IntColumn:
    """One column of `_TrackStore.ints`, read and written as an int attribute of a `_Track`."""

    def __init__(self, column: int) -> None:
        self._column = column

    def __get__(self, track: _Track, owner: type[_Track] | None = None) -> int:
        return int(track._s.ints[track._b, self._column])

    def __set__(self, track: _Track, value: int) -> None:
        track._s.ints[track._b, self._column] = value


class _Track:
    """One body's SE(3) filter (`_TrackStore` row b): position `p` (3,) mm, rotation `r` (3, 3), velocity `v`
    and angular velocity `w` (world frame) as Python floats [3] (the slow path's 3-vectors are cheaper as
    floats than as numpy calls); `coast` frames since the last fit, `t_ns`/`frame` of the last fit."""

    __slots__ = ("_b", "_s")

    def __init__(self, store: _TrackStore, b: int) -> None:
        self._s, self._b = store, b

    @property
    def p(self) -> FloatArray:
        row: FloatArray = self._s.p[self._b]
        return row

    @p.setter
    def p(self, value: FloatArray) -> None:
        self._s.p[self._b] = value

    @property
    def r(self) -> FloatArray:
        row: FloatArray = self._s.r[self._b]
        return row

    @r.setter
    def r(self, value: FloatArray) -> None:
        self._s.r[self._b] = value

    @property
    def v(self) -> list[float]:
        return list(self._s.v[self._b].tolist())

    @v.setter
    def v(self, value: list[float]) -> None:
        self._s.v[self._b] = value

    @property
    def w(self) -> list[float]:
        return list(self._s.w[self._b].tolist())

    @w.setter
    def w(self, value: list[float]) -> None:
        self._s.w[self._b] = value

    coast = _IntColumn(_TrackStore.COAST)
    updates = _IntColumn(_TrackStore.UPDATES)
    t_ns = _IntColumn(_TrackStore.T_NS)
    frame = _IntColumn(_TrackStore.FRAME)

    def predict(self, dt_s: float) -> tuple[FloatArray, FloatArray]:
        """Constant velocity: p + v·dt and exp(ω·dt)·R."""
        px, py, pz = self.p.tolist()
        vx, vy, vz = self.v
        wx, wy, wz = self.w
        p = np.array([px + vx * dt_s, py + vy * dt_s, pz + vz * dt_s])
        return p, rotvec_exp((wx * dt_s, wy * dt_s, wz * dt_s)) @ self.r

    def correct(
        self, p_m: FloatArray, r_m: FloatArray, pred: tuple[FloatArray, FloatArray], dt_s: float, alpha: float,
        beta: float, alpha_r: float,
    ) -> None:  # fmt: skip
        """The α-β update on SE(3): position residual and rotation-vector residual log(R_m R_predᵀ)."""
        p_pred, r_pred = pred
        pm, pp = p_m.tolist(), p_pred.tolist()
        rp = [pm[0] - pp[0], pm[1] - pp[1], pm[2] - pp[2]]
        rr = rotvec_log(r_m @ r_pred.T).tolist()
        # a second sight, or back from coasting: the whole residual (velocity from the jump)
        first = self.updates == 1 or self.coast > 0
        a, b, ar = (1.0, 1.0, 1.0) if first else (alpha, beta, alpha_r)
        self.p = np.array([pp[0] + a * rp[0], pp[1] + a * rp[1], pp[2] + a * rp[2]])
        self.r = rotvec_exp((ar * rr[0], ar * rr[1], ar * rr[2])) @ r_pred
        if dt_s > 0:
            k = b / dt_s
            self.v = [self.v[i] + k * rp[i] for i in range(3)]
            self.w = [self.w[i] + k * rr[i] for i in range(3)]
        self.updates += 1


@dataclass(frozen=True)
class _Model:
    """Precomputed geometry of one definition: distances (K, K), triangles (T, 3) with sides (T, 3), and which
    triangles are ambiguous (T,) (shared with another body or itself)."""

    body: RigidBodyDefinition
    dist: FloatArray
    tri: IntArray
    sides: FloatArray
    ambiguous: NDArray[np.bool_]
    rows: IntArray  # arange(K)
    index: int  # its row in the tracker's `_TrackStore` and `_Batch`
    centroid: FloatArray  # (3,)
    centred: FloatArray  # (K, 3) markers − centroid
    centred_sq: float  # Σ |centred|²


@dataclass(frozen=True)
class _Fit:
    r: FloatArray
    t: FloatArray
    rms_mm: float
    body_idx: IntArray  # (k,) which body markers
    point_idx: IntArray  # (k,) rows of the candidate points


def _weight_residual_px(fused: FusedFrame) -> FloatArray | None:
    """The residual each fused marker is weighted by (4. Weighted): its own, at least `TWO_VIEW_PX` when it was
    triangulated from 2 views and `THREE_VIEW_PX` from 3; None when the mode gives no residual."""
    if len(fused.residual_px) != len(fused):
        return None
    res = fused.residual_px
    if len(fused.camera_mask) == len(fused):
        views = np.bitwise_count(fused.camera_mask)
        floor = np.where(views == 2, TWO_VIEW_PX, np.where(views == 3, THREE_VIEW_PX, 0.0))
        res = np.fmax(res, floor)
    return res


class RigidBodyTracker:
    """The poses of `bodies` from each `FusedFrame` (module docstring). `rate_hz` times a step when frames
    carry no time. One thread; `set_bodies` keeps the tracks of bodies whose name and geometry stay."""

    def __init__(
        self,
        bodies: Sequence[RigidBodyDefinition] = (),
        rate_hz: float = 120.0,
        options: RigidTrackerOptions | None = None,
    ) -> None:
        self.options = options or RigidTrackerOptions()
        self.rate_hz = rate_hz
        self._models: list[_Model] = []
        self._store = _TrackStore(0)
        self.compiled_steps = 0  # frame sets done whole by `mvcap.kernels.rigid_track`
        self._params: tuple[float, FloatArray] | None = None  # (rate_hz, `rigid_track`'s params)
        self._weights: FloatArray | None = None  # this frame's point weights (`step`)
        self._gains: dict[tuple[str | int, ...], float] = {}  # rotation gain per body and marker subset
        self.set_bodies(bodies)

    @property
    def bodies(self) -> tuple[RigidBodyDefinition, ...]:
        return tuple(m.body for m in self._models)

    def set_bodies(self, bodies: Sequence[RigidBodyDefinition]) -> None:
        names = [b.name for b in bodies]
        if len(set(names)) != len(names):
            raise ConfigError(f"rigid bodies: names must be unique, got {', '.join(names)}")
        self._gains.clear()
        lim = SIMILARITY_FACTOR * self.options.distance_tol_mm
        old = {m.body.name: m for m in self._models}
        store = _TrackStore(len(bodies))
        models = []
        for index, b in enumerate(bodies):
            tri, sides = _triangles(b)
            amb = _self_ambiguous(b, lim)
            s = _sorted_sides(sides)
            for other in bodies:
                if other is not b:
                    so = _sorted_sides(_triangles(other)[1])
                    amb |= np.max(np.abs(s[:, None] - so[None]), axis=2).min(axis=1) < lim
            cb = b.markers_mm.mean(axis=0)
            bc = b.markers_mm - cb
            models.append(
                _Model(
                    b, _pairwise(b.markers_mm), tri, sides, amb, np.arange(b.n_markers), index, cb, bc,
                    float(np.einsum("ij,ij->", bc, bc)),
                )
            )  # fmt: skip
            prev = old.get(b.name)
            if prev is not None and (
                prev.body.markers_mm.shape == b.markers_mm.shape
                and np.allclose(prev.body.markers_mm, b.markers_mm)
            ):
                store.copy_row(self._store, prev.index, index)  # the same body: its track goes on
        self._models = models
        self._names = [(m.body.name, m.body.n_markers, m.rows) for m in models]  # the poses' constants
        self._store = store
        self._batch = _Batch.of(models)

    def reset(self) -> None:
        self._store.ints[:, _TrackStore.ALIVE] = 0

    def step(self, fused: FusedFrame, t_ns: int = 0) -> tuple[RigidBodyPose, ...]:
        """Every body's pose for this frame, in definition order. `t_ns` is the frame set's sensor time (the
        tracker's); when 0 or not increasing, frame indices at `rate_hz` time the filter."""
        if not self._models:
            return ()
        res_all = _weight_residual_px(fused)  # each marker's residual as weighted (4. Weighted)
        if kernels.active():  # the usual frame set whole, compiled (None: it is not one)
            done = self._compiled_step(fused, t_ns, _EMPTY_F if res_all is None else res_all)
            if done is not None:
                return done
        ok = np.isfinite(fused.p_mm).all(axis=1)
        ok &= (fused.marker_class != MarkerClass.PREDICTED) & (fused.marker_class != 0)
        rows = np.flatnonzero(ok)
        points = fused.p_mm[rows]
        ids = fused.ids[rows]
        used = np.zeros(rows.size, dtype=bool)
        res_px = None if res_all is None else res_all[rows]
        # a marker's weight in the pose (4. Weighted); NaN (a mode that gives no residual): the floor's
        self._weights = (
            None if res_px is None else 1.0 / (RESIDUAL_FLOOR_PX**2 + np.nan_to_num(res_px, nan=0.0) ** 2)
        )
        poses: dict[str, RigidBodyPose] = {}
        order = sorted(range(len(self._models)), key=self._priority)
        timing = {i: self._timing(self._models[i], fused, t_ns) for i in order}
        fast = self._batch_gated(timing, points)
        compiled = kernels.active()
        if compiled and len(fast) == len(order):  # every body in step 1's clean case (the usual frame set)
            taken = [j for i in order for j in fast[i][0].point_idx.tolist()]
            if len(set(taken)) == len(taken):  # no point wanted by two: each body takes its own in turn
                every = [(i, self._weighted(self._models[i], fast[i][0], points), fast[i][1]) for i in order]
                poses = self._correct_quick(every, timing, fused, t_ns, ids)
                return tuple(poses[m.body.name] for m in self._models)
        quick: list[tuple[int, _Fit, tuple[FloatArray, FloatArray]]] = []
        for i in order:
            model = self._models[i]
            f = fast.get(i)
            if compiled and f is not None and not used[f[0].point_idx].any():
                used[f[0].point_idx] = True  # step 1's clean case: filtered below, all bodies at once
                quick.append((i, self._weighted(model, f[0], points), f[1]))
                continue
            poses[model.body.name] = self._step_body(model, fused, t_ns, points, ids, used, timing[i], f)
        if quick:
            poses.update(self._correct_quick(quick, timing, fused, t_ns, ids))
        return tuple(poses[m.body.name] for m in self._models)

    def _compiled_step(
        self, fused: FusedFrame, t_ns: int, res: FloatArray
    ) -> tuple[RigidBodyPose, ...] | None:
        """The usual frame set whole, compiled (`mvcap.kernels.rigid_track`: every body tracked and found in its
        gate, step 1's clean case, then 4. Weighted by `res` (N,; (0,): no weights)) and the filter): what `step`'s
        Python path gives, or None (nothing changed) when the frame set needs it."""
        o = self.options
        if self._params is None or self._params[0] != self.rate_hz:
            params = (self.rate_hz, o.gate_mm, o.gate_growth_mm, o.max_gate_mm, FAST_ACCEPT * o.distance_tol_mm,
                      o.alpha, o.beta, o.alpha_rotation, RESIDUAL_FLOOR_PX**2, WEIGHT_SPREAD)  # fmt: skip
            self._params = (self.rate_hz, np.array(params, dtype=np.float64))
        bt = self._batch
        clock = (int(t_ns), int(fused.frame_index), _PREDICTED)
        out = kernels.rigid_track(
            (fused.p_mm, fused.marker_class, res, fused.ids),
            (bt.far, bt.centred, bt.centroid, bt.centred_sq, bt.n_markers), self._store.arrays(), clock,
            self._params[1],
        )  # fmt: skip
        if out is None:
            return None
        self.compiled_steps += 1
        frame = fused.frame_index
        t, q, v, w, rms, marker_ids = out
        measured = BodyStatus.MEASURED
        return tuple(
            RigidBodyPose(
                name, frame, t_ns, measured, t[b], q[b], v[b], w[b], float(rms[b]), marker_ids[b, :k], rows
            )
            for b, (name, k, rows) in enumerate(self._names)
        )

    def _correct_quick(
        self,
        quick: list[tuple[int, _Fit, tuple[FloatArray, FloatArray]]],
        timing: dict[int, tuple[float, float] | None],
        fused: FusedFrame,
        t_ns: int,
        ids: IntArray,
    ) -> dict[str, RigidBodyPose]:
        """`_step_body` of the bodies in step 1's clean case (their fit `_Fit` and prediction), with the
        compiled filter correction (`mvcap.kernels.rigid_correct`, the reference `_Track.correct`) for all."""
        o = self.options
        models = [self._models[i] for i, _, _ in quick]
        tracks = [_Track(self._store, m.index) for m in models]
        fits = [f for _, f, _ in quick]
        first = np.array([t.updates == 1 or t.coast > 0 for t in tracks])
        gain = np.array([self._rotation_gain(m, f) for m, f in zip(models, fits, strict=True)])
        gains = (np.where(first, 1.0, o.alpha), np.where(first, 1.0, o.beta), np.where(first, 1.0, gain))
        v, w = np.array([t.v for t in tracks]), np.array([t.w for t in tracks])
        p, r, q = kernels.rigid_correct(
            (np.array([f.t for f in fits]), np.array([f.r for f in fits])),
            (np.array([pr[0] for _, _, pr in quick]), np.array([pr[1] for _, _, pr in quick])),
            (v, w), np.array([timing[i][0] for i, _, _ in quick]), gains,  # type: ignore[index]
        )  # fmt: skip
        out = {}
        for n, (model, tr, fit) in enumerate(zip(models, tracks, fits, strict=True)):
            tr.p, tr.r, tr.v, tr.w = p[n], r[n], v[n].tolist(), w[n].tolist()
            tr.updates += 1
            tr.coast, tr.t_ns, tr.frame = 0, t_ns, fused.frame_index
            name = model.body.name
            out[name] = RigidBodyPose(
                name, fused.frame_index, t_ns, BodyStatus.MEASURED, fit.t, q[n], v[n], w[n], fit.rms_mm,
                ids[fit.point_idx], fit.body_idx,
            )  # fmt: skip
        return out

    def _timing(self, model: _Model, fused: FusedFrame, t_ns: int) -> tuple[float, float] | None:
        """(dt s since the body's last fit, its gate mm), or None for a body with no track."""
        tr = self._store.track(model.index)
        if tr is None:
            return None
        o = self.options
        dt_s = (
            (t_ns - tr.t_ns) / 1e9
            if t_ns > tr.t_ns > 0
            else max(fused.frame_index - tr.frame, 1) / self.rate_hz
        )
        return dt_s, min(o.gate_mm + o.gate_growth_mm * tr.coast, o.max_gate_mm)

    def _batch_gated(
        self, timing: dict[int, tuple[float, float] | None], points: FloatArray
    ) -> dict[int, tuple[_Fit, tuple[FloatArray, FloatArray]]]:
        """Step 1 for every tracked body at once (one distance matrix, one batched SVD): the bodies whose every
        marker has its own nearest point inside the gate and whose fit is clean (RMS ≤ `FAST_ACCEPT` ×
        `distance_tol_mm`). The rest go the body-by-body way (`_gated`, `_search`)."""
        alive = [i for i, t in timing.items() if t is not None]
        if not alive or points.shape[0] < 3:
            return {}
        bt = self._batch
        idx = np.asarray(alive)
        st = self._store
        dt = np.array([timing[i][0] for i in alive])  # type: ignore[index]
        gate = np.array([timing[i][1] for i in alive])  # type: ignore[index]
        state = (st.p[idx], st.r[idx])
        speed = (st.v[idx], st.w[idx])
        fast_rms = FAST_ACCEPT * self.options.distance_tol_mm
        if kernels.active():
            every = alive == list(range(len(self._models)))
            rows = slice(None) if every else idx  # every body tracked, in order: the batch as it is, uncopied
            g = kernels.rigid_gate(
                points, (bt.far[rows], bt.centred[rows], bt.centroid[rows], bt.centred_sq[rows], bt.n_markers[rows]),
                (*state, *speed), dt, gate, fast_rms,
            )  # fmt: skip
            good, nearest, r, t, rms, p_pred, r_pred = g
        else:
            good, nearest, r, t, rms, p_pred, r_pred = self._gate_reference(
                idx, points, state, speed, dt, gate, fast_rms
            )
        k = bt.count[idx]
        out = {}
        for b in np.flatnonzero(good).tolist():
            i = alive[b]
            n_k = int(k[b])
            jj = nearest[b, :n_k]
            if len(set(jj.tolist())) != n_k:
                continue  # two markers on one point: the careful way
            out[i] = (_Fit(r[b], t[b], float(rms[b]), self._models[i].rows, jj), (p_pred[b], r_pred[b]))
        return out

    def _gate_reference(
        self,
        idx: IntArray,
        points: FloatArray,
        state: tuple[FloatArray, FloatArray],
        speed: tuple[FloatArray, FloatArray],
        dt: FloatArray,
        gate: FloatArray,
        fast_rms: float,
    ) -> tuple[NDArray[np.bool_], IntArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
        """`_batch_gated`'s NumPy reference (`mvcap.kernels.rigid_gate` the compiled one) for the tracked bodies
        `idx` (B,) with poses `state` p (B, 3), R (B, 3, 3) and `speed` v (B, 3), ω (B, 3): good (B,), nearest
        (B, Kmax), the fits R (B, 3, 3), t (B, 3), RMS (B,) and the predictions p (B, 3), R (B, 3, 3)."""
        bt = self._batch
        p_pred = state[0] + speed[0] * dt[:, None]
        r_pred = _exp_batch(speed[1] * dt[:, None]) @ state[1]
        where = np.einsum("bij,bkj->bki", r_pred, bt.far[idx]) + p_pred[:, None, :]  # (B, Kmax, 3)
        diff = where[:, :, None, :] - points[None, None, :, :]
        d2 = np.einsum("bkni,bkni->bkn", diff, diff)
        nearest = np.argmin(d2, axis=2)  # (B, Kmax)
        dk = d2.min(axis=2)
        real = bt.real[idx]
        full = ((dk < (gate * gate)[:, None]) | ~real).all(axis=1)
        if not full.any():
            return full, nearest, r_pred, p_pred, np.full(idx.size, np.inf), p_pred, r_pred
        q = points[nearest]  # (B, Kmax, 3); pad rows hold some point, weighted out below
        k = bt.count[idx]
        cq = np.einsum("bk,bki->bi", real, q) / k[:, None]
        r, sv = proper_rotation(np.einsum("bki,bkj->bij", bt.centred[idx], q))
        q2 = np.einsum("bk,bki,bki->b", real, q, q) - k * np.einsum("bi,bi->b", cq, cq)
        rms = np.sqrt(np.maximum(q2 + bt.centred_sq[idx] - 2.0 * sv.sum(axis=1), 0.0) / k)
        t = cq - np.einsum("bij,bj->bi", r, bt.centroid[idx])
        good = full & (rms <= fast_rms)
        return good, nearest, r, t, rms, p_pred, r_pred

    def _priority(self, index: int) -> int:
        tr = self._store.track(index)
        return tr.coast if tr is not None else 1 << 30

    def _step_body(
        self,
        model: _Model,
        fused: FusedFrame,
        t_ns: int,
        points: FloatArray,
        ids: IntArray,
        used: NDArray[np.bool_],
        timing: tuple[float, float] | None,
        fast: tuple[_Fit, tuple[FloatArray, FloatArray]] | None,
    ) -> RigidBodyPose:
        o = self.options
        name = model.body.name
        tr = self._store.track(model.index)
        dt_s, gate = timing if timing is not None else (0.0, o.gate_mm)
        pred: tuple[FloatArray, FloatArray] | None = None
        fit: _Fit | None = None
        if fast is not None and not used[fast[0].point_idx].any():
            fit, pred = fast
        elif tr is not None:
            pred = tr.predict(dt_s)
            fit = self._gated(model, pred, gate, points, used)
        searched = fit is None
        if searched:
            fit = self._search(model, pred, gate, points, used)
        if fit is None:
            return self._unmeasured(model, tr, fused, t_ns, dt_s, pred)
        used[fit.point_idx] = True
        fit = self._weighted(model, fit, points)
        if tr is None or searched:  # found by its geometry: a new track (its old velocity explains nothing)
            tr = self._store.start(model.index, fit.t, fit.r)
        else:
            pred = pred or tr.predict(dt_s)
            alpha_r = self._rotation_gain(model, fit)
            tr.correct(fit.t, fit.r, pred, dt_s, o.alpha, o.beta, alpha_r)
            tr.coast = 0
        tr.t_ns, tr.frame = t_ns, fused.frame_index
        # The rotation reported is the filter's: the fit blended with the prediction (position: the fit).
        r_out = tr.r
        return RigidBodyPose(
            name, fused.frame_index, t_ns, BodyStatus.MEASURED, fit.t, quat_from_matrix(r_out), np.array(tr.v),
            np.array(tr.w), fit.rms_mm, ids[fit.point_idx], fit.body_idx,
        )  # fmt: skip

    def _rotation_gain(self, model: _Model, fit: _Fit) -> float:
        """The filter's rotation gain for this fit, a scalar Kalman gain P / (P + R): R, the fit's rotation
        variance, ∝ tr(J⁻¹) with J = Σ (|b|² I − b bᵀ) over the markers used (b about their centroid: the
        inertia of the lever arms); P is set so that a fit with every marker gets `alpha_rotation`. A fit on
        3 markers of 4, or on a short or thin triangle, so leans more on the prediction; a well-spread fit
        barely at all (a real turn is not smoothed away)."""
        a_full = self.options.alpha_rotation
        if a_full >= 1.0 or fit.body_idx.size == model.body.n_markers:
            return a_full
        key = (model.body.name, *fit.body_idx.tolist())
        gain = self._gains.get(key)
        if gain is None:  # once per body and subset of its markers
            r_fit = _rotation_variance(model.body.markers_mm[fit.body_idx])
            p_prior = _rotation_variance(model.body.markers_mm) * a_full / (1.0 - a_full)
            gain = self._gains[key] = p_prior / (p_prior + r_fit)
        return gain

    def _weighted(self, model: _Model, fit: _Fit, points: FloatArray) -> _Fit:
        """The fit's matches refitted with each point weighted by its residual (module docstring, 4.): the
        weighted Kabsch solution (weighted centroids, `mvcap.geometry.proper_rotation` of the weighted
        cross-covariance); `rms_mm` stays the unweighted RMS of the markers' distances to the new pose."""
        if self._weights is None:
            return fit
        w = self._weights[fit.point_idx]
        if float(w.max()) <= WEIGHT_SPREAD * float(w.min()):
            return fit
        body = model.body.markers_mm[fit.body_idx]
        q = points[fit.point_idx]
        w = w / w.sum()
        cb, cq = w @ body, w @ q
        r, _ = proper_rotation((body - cb).T @ ((q - cq) * w[:, None]))
        t = cq - r @ cb
        d = q - (body @ r.T + t)
        rms = math.sqrt(float(np.einsum("ij,ij->", d, d)) / q.shape[0])
        return _Fit(r, t, rms, fit.body_idx, fit.point_idx)

    def _unmeasured(
        self,
        model: _Model,
        tr: _Track | None,
        fused: FusedFrame,
        t_ns: int,
        dt_s: float,
        pred: tuple[FloatArray, FloatArray] | None,
    ) -> RigidBodyPose:
        """A predicted pose while the body coasts (`max_coast_frames`), else lost (NaN, the track forgotten)."""
        name = model.body.name
        if tr is None or pred is None or tr.coast + 1 > self.options.max_coast_frames:
            self._store.drop(model.index)
            return RigidBodyPose(
                name, fused.frame_index, t_ns, BodyStatus.LOST, _NAN3, _NAN4, _NAN3, _NAN3, math.nan, _EMPTY,
                _EMPTY,
            )  # fmt: skip
        tr.coast += (
            1  # the filter is not moved: the next prediction runs from the last fit over the whole gap
        )
        return RigidBodyPose(
            name, fused.frame_index, t_ns, BodyStatus.PREDICTED, pred[0], quat_from_matrix(pred[1]), np.array(tr.v),
            np.array(tr.w), math.nan, _EMPTY, _EMPTY,
        )  # fmt: skip

    def _consistent(self, model: _Model, kk: IntArray, jj: IntArray, points: FloatArray) -> NDArray[np.bool_]:
        """Which of the matches (body marker kk[i] ↔ point jj[i]) to keep: drop the one breaking most body
        distances (beyond `distance_tol_mm`) until none is broken. Returns a mask over the matches."""
        body_d = model.dist if kk.size == model.body.n_markers else model.dist[np.ix_(kk, kk)]
        bad = np.abs(_pairwise(points[jj]) - body_d) > self.options.distance_tol_mm
        keep = np.ones(kk.size, dtype=bool)
        if not bad.any():
            return keep
        while keep.sum() >= 3:
            sub = bad[np.ix_(keep, keep)]
            counts = sub.sum(axis=1)
            if not counts.any():
                return keep
            keep[np.flatnonzero(keep)[int(np.argmax(counts))]] = False
        return np.zeros(kk.size, dtype=bool)

    def _fit(self, model: _Model, kk: IntArray, jj: IntArray, points: FloatArray) -> _Fit | None:
        """Kabsch fit of body markers `kk` to points `jj`; the RMS from the singular values (Σ|q_c|² + Σ|b_c|²
        − 2 Σ d_i s_i = the summed squared residual), so no residual is formed on the hot path."""
        k = kk.size
        if k == model.body.n_markers:
            bc, cb, b2 = model.centred, model.centroid, model.centred_sq
        else:
            body = model.body.markers_mm[kk]
            cb = body.mean(axis=0)
            bc = body - cb
            b2 = float(np.einsum("ij,ij->", bc, bc))
        q = points[jj]
        cq = q.sum(axis=0) / k
        r, sv = proper_rotation(bc.T @ q)  # Σ bc = 0, so q need not be centred
        s1, s2, s3 = sv.tolist()
        q2 = float(np.einsum("ij,ij->", q, q)) - k * float(cq @ cq)
        rms = math.sqrt(max(q2 + b2 - 2.0 * (s1 + s2 + s3), 0.0) / k)
        if rms > self.options.max_rms_mm:
            return None
        return _Fit(r, cq - r @ cb, rms, kk, jj)

    def _gated(
        self,
        model: _Model,
        pred: tuple[FloatArray, FloatArray] | None,
        gate: float,
        points: FloatArray,
        used: NDArray[np.bool_],
    ) -> _Fit | None:
        if pred is None or points.shape[0] < 3:
            return None
        p_pred, r_pred = pred
        where = model.body.markers_mm @ r_pred.T + p_pred  # (K, 3) predicted markers
        diff = where[:, None, :] - points[None, :, :]
        d2 = np.einsum("kni,kni->kn", diff, diff)
        d2[:, used] = np.inf
        nearest = np.argmin(d2, axis=1)
        dk = d2[model.rows, nearest]
        ok = dk < gate * gate
        kk = np.flatnonzero(ok)
        if kk.size < 3:
            return None
        jj = nearest[kk]
        if len(set(jj.tolist())) != jj.size:  # two body markers on one point: the nearer keeps it
            keep = np.ones(kk.size, dtype=bool)
            for j in np.unique(jj):
                same = np.flatnonzero(jj == j)
                if same.size > 1:
                    keep[same] = False
                    keep[same[int(np.argmin(dk[kk[same]]))]] = True
            kk, jj = kk[keep], jj[keep]
            if kk.size < 3:
                return None
        fit = self._fit(model, kk, jj, points)
        if fit is not None and fit.rms_mm <= FAST_ACCEPT * self.options.distance_tol_mm:
            return fit  # every marker within ~1 mm of its place: the distances agree, no need to check them
        keep = self._consistent(model, kk, jj, points)
        if keep.sum() < 3:
            return None
        return self._trimmed(model, self._fit(model, kk[keep], jj[keep], points), points)

    def _trimmed(self, model: _Model, fit: _Fit | None, points: FloatArray) -> _Fit | None:
        """Drop the one marker far worse than the rest (a blob merged with a neighbour's, a marker knocked on
        its post): its residual above `TRIM_MM` and `TRIM_FACTOR` × the others' median, with ≥ 3 left."""
        if fit is None or fit.body_idx.size < 4 or fit.rms_mm <= FAST_ACCEPT * self.options.distance_tol_mm:
            return fit
        body = model.body.markers_mm[fit.body_idx]
        res = np.linalg.norm(points[fit.point_idx] - (body @ fit.r.T + fit.t), axis=1)
        worst = int(np.argmax(res))
        rest = np.delete(res, worst)
        if res[worst] < TRIM_MM or res[worst] < TRIM_FACTOR * float(np.median(rest)):
            return fit
        keep = np.ones(res.size, dtype=bool)
        keep[worst] = False
        better = self._fit(model, fit.body_idx[keep], fit.point_idx[keep], points)
        return better if better is not None and better.rms_mm < fit.rms_mm else fit

    def _search(
        self,
        model: _Model,
        pred: tuple[FloatArray, FloatArray] | None,
        gate: float,
        points: FloatArray,
        used: NDArray[np.bool_],
    ) -> _Fit | None:
        """The body from its geometry alone (module docstring, step 2)."""
        free = np.flatnonzero(~used)
        if free.size < 3:
            return None
        q = points[free]
        dq = _pairwise(q)
        tol = self.options.distance_tol_mm
        body = model.body.markers_mm
        best: tuple[int, float, _Fit] | None = None
        for t_i in range(model.tri.shape[0]):
            a, b, c = model.tri[t_i]
            s_ab, s_bc, s_ac = model.sides[t_i]
            ii, jj = np.nonzero(np.abs(dq - s_ab) < tol)
            if ii.size == 0:
                continue
            m_bc = np.abs(dq - s_bc) < tol
            m_ac = np.abs(dq - s_ac) < tol
            pair, kk = np.nonzero(m_bc[jj] & m_ac[ii])
            for h in range(pair.size):
                trip = np.array([ii[pair[h]], jj[pair[h]], kk[h]])
                cand = self._hypothesis(model, np.array([a, b, c]), trip, q, body)
                if cand is None:
                    continue
                n_in, fit = cand
                if n_in == 3 and model.ambiguous[t_i] and not self._in_gate(fit, pred, gate):
                    continue  # a triangle another body (or this one) also has: never re-acquired from it
                if (
                    pred is not None
                    and n_in < model.body.n_markers
                    and not self._in_gate(fit, pred, 4 * gate)
                ):
                    continue  # a partial match far from where the body is expected
                if best is None or (n_in, -fit.rms_mm) > (best[0], -best[1]):
                    best = (n_in, fit.rms_mm, fit)
            if best is not None and best[0] == model.body.n_markers:
                break
        if best is None:
            return None
        fit = best[2]
        return _Fit(fit.r, fit.t, fit.rms_mm, fit.body_idx, free[fit.point_idx])

    def _hypothesis(
        self, model: _Model, tri: IntArray, trip: IntArray, q: FloatArray, body: FloatArray
    ) -> tuple[int, _Fit] | None:
        """Fit the triangle, then take every body marker landing within `inlier_mm` of a point; refit."""
        r, t, _ = kabsch(body[tri], q[trip])
        where = body @ r.T + t
        diff = where[:, None, :] - q[None, :, :]
        d2 = np.einsum("kni,kni->kn", diff, diff)
        nearest = np.argmin(d2, axis=1)
        ok = d2[np.arange(body.shape[0]), nearest] < self.options.inlier_mm**2
        ok[tri] = True
        kk = np.flatnonzero(ok)
        jj = nearest[kk]
        jj[np.searchsorted(kk, tri)] = trip
        if np.unique(jj).size != jj.size:
            kk, jj = tri, trip
        keep = self._consistent(model, kk, jj, q)
        if keep.sum() < 3:
            return None
        fit = self._fit(model, kk[keep], jj[keep], q)
        return None if fit is None else (int(keep.sum()), fit)

    @staticmethod
    def _in_gate(fit: _Fit, pred: tuple[FloatArray, FloatArray] | None, gate: float) -> bool:
        return pred is not None and float(np.linalg.norm(fit.t - pred[0])) < gate


@dataclass(frozen=True)
class _Batch:
    """Every body's markers padded to the most any body has, Kmax, for the batched gate: `far` (B, Kmax, 3)
    (pad rows 1e9 mm away: never in a gate), `centred` (B, Kmax, 3) markers − centroid (pad rows 0),
    `centroid` (B, 3), `centred_sq` (B,), `count` (B,) markers, `real` (B, Kmax) which rows are markers."""

    far: FloatArray
    centred: FloatArray
    centroid: FloatArray
    centred_sq: FloatArray
    count: FloatArray
    real: NDArray[np.bool_]
    n_markers: IntArray  # `count` as integers (the compiled gate's)

    @classmethod
    def of(cls, models: Sequence[_Model]) -> _Batch:
        k_max = max((m.body.n_markers for m in models), default=3)
        n = len(models)
        far = np.full((n, k_max, 3), 1e9)
        centred = np.zeros((n, k_max, 3))
        real = np.zeros((n, k_max), dtype=bool)
        for b, m in enumerate(models):
            k = m.body.n_markers
            far[b, :k] = m.body.markers_mm
            centred[b, :k] = m.centred
            real[b, :k] = True
        centroid = np.array([m.centroid for m in models]).reshape(n, 3)
        centred_sq = np.array([m.centred_sq for m in models], dtype=np.float64)
        count = np.array([m.body.n_markers for m in models], dtype=np.float64)
        return cls(far, centred, centroid, centred_sq, count, real, count.astype(np.int64))


def _exp_batch(w: FloatArray) -> FloatArray:
    """Rotation matrices (B, 3, 3) of rotation vectors (B, 3) (Rodrigues, batched)."""
    th2 = np.einsum("bi,bi->b", w, w)
    # a frame's turn (< 0.1 rad): the series of sin θ/θ and (1 − cos θ)/θ², good to 1e-9
    if float(th2.max()) < 1e-2:
        a = 1.0 - th2 / 6.0 + th2 * th2 / 120.0
        b = 0.5 - th2 / 24.0 + th2 * th2 / 720.0
    else:
        th = np.sqrt(th2)
        small = th2 < 1e-18
        safe = np.where(small, 1.0, th)
        a = np.where(small, 1.0, np.sin(safe) / safe)
        b = np.where(small, 0.5, (1.0 - np.cos(safe)) / np.where(small, 1.0, th2))
    k = np.zeros((w.shape[0], 3, 3))
    k[:, 0, 1], k[:, 0, 2], k[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    k[:, 1, 0], k[:, 2, 0], k[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.asarray(np.eye(3) + a[:, None, None] * k + b[:, None, None] * (k @ k), dtype=np.float64)
