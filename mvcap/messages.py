"""The messages between stages: camera frame → 2D blobs → subsystem local tracks → fused tracks → feedback.

These are the boundaries of the distributed architecture (paper §II, Fig. 1). Every message except `Frame`
is plain data with `to_dict()` / `from_dict()` into JSON-safe types, so that subsystems on capture nodes and a
fusion centre elsewhere can exchange them over any messaging engine, and so that MCAP records them as they are.

Arrays are struct-of-arrays (one row per blob or marker) so that the hot path never builds per-marker objects.
NaN marks an unobserved value. Timestamps are monotonic nanoseconds (`time.monotonic_ns()` domain).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from enum import IntEnum
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]


class TrackState(IntEnum):
    """2D tracking state of a marker in one camera (paper §IV, Tables I–III)."""

    INVISIBLE = 0
    RIGHT = 1
    OCCLUDED = 2
    NEW = 3


class MarkerClass(IntEnum):
    """The paper's five classes of marker (§III.B.2)."""

    SUBSYSTEM = 1  # visible in ≥1 subsystem, right state: fuse the 3D positions
    TEMPORARY_PAIR = 2  # in no subsystem but in ≥2 cameras in right state: temporary pair, cross line
    PREDICTED = 3  # in neither: replaced by the prediction
    NEW = 4  # new in a subsystem: associate (Steps 5–6) before fusing
    OCCLUDED = 5  # occluded in a subsystem: only feed the fused track back


@dataclass(frozen=True, eq=False)
class Frame:
    """One image from one camera. `image` is (H, W) uint8 and must not be written to.

    `t_sensor_ns` is the camera's own timestamp (or the trigger's) and `t_host_ns` is `time.monotonic_ns()`
    taken right after the grab. `trigger_seq` is -1 in free-run mode.
    """

    camera_id: int
    driver_seq: int
    trigger_seq: int
    t_sensor_ns: int
    t_host_ns: int
    image: NDArray[np.uint8]
    exposure_us: float = math.nan


def _arr(values: Any, dtype: Any, shape_tail: tuple[int, ...]) -> Any:
    a = np.asarray(values, dtype=dtype)
    if a.size == 0:
        return np.zeros((0, *shape_tail), dtype=dtype)
    return a.reshape((-1, *shape_tail))


def _nan_to_none(a: FloatArray) -> list[Any]:
    out: list[Any] = np.where(np.isfinite(a), a, np.nan).tolist()

    def fix(x: Any) -> Any:
        if isinstance(x, list):
            return [fix(v) for v in x]
        return None if isinstance(x, float) and math.isnan(x) else x

    return [fix(v) for v in out]


def _none_to_nan(values: Any) -> Any:
    if isinstance(values, list):
        return [_none_to_nan(v) for v in values]
    return math.nan if values is None else values


@dataclass(frozen=True, eq=False)
class Blobs2D:
    """Detected blobs of one camera frame. Arrays have one row per blob: `xy_px` (N, 2) distorted pixels.

    Shape: `area_px` (N,) pixels above threshold; `moments_px2` (N, 3) the grey-level second central moments
    μ20/μ00, μ11/μ00, μ02/μ00 (the blob's covariance σxx², σxy, σyy², px²; NaN = not given); `peak_count` (N,)
    separate intensity peaks (2 for two touching markers; 0 = not given). The halves of a split blob keep the
    whole blob's moments and peak count."""

    camera_id: int
    frame_index: int
    t_ns: int
    xy_px: FloatArray
    area_px: FloatArray = field(default_factory=lambda: np.zeros(0))
    radius_px: FloatArray = field(default_factory=lambda: np.zeros(0))
    roundness: FloatArray = field(default_factory=lambda: np.zeros(0))
    peak: FloatArray = field(default_factory=lambda: np.zeros(0))
    merged: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))
    moments_px2: FloatArray = field(default_factory=lambda: np.zeros((0, 3)))
    peak_count: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    def __len__(self) -> int:
        return int(self.xy_px.shape[0])

    def to_dict(self) -> dict[str, Any]:
        return {
            "camera_id": self.camera_id,
            "frame_index": self.frame_index,
            "t_ns": self.t_ns,
            "xy_px": np.round(self.xy_px, 4).tolist(),
            "area_px": np.round(self.area_px, 2).tolist(),
            "radius_px": np.round(self.radius_px, 3).tolist(),
            "roundness": np.round(self.roundness, 3).tolist(),
            "peak": np.round(self.peak, 1).tolist(),
            "merged": self.merged.astype(bool).tolist(),
            "moments_px2": _nan_to_none(np.round(self.moments_px2, 4)),
            "peak_count": self.peak_count.astype(np.int64).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Blobs2D:
        n = len(d["xy_px"])

        def col(key: str) -> FloatArray:
            return _arr(d.get(key) or np.zeros(n), np.float64, ())  # type: ignore[no-any-return]

        return cls(
            camera_id=int(d["camera_id"]),
            frame_index=int(d["frame_index"]),
            t_ns=int(d["t_ns"]),
            xy_px=_arr(d["xy_px"], np.float64, (2,)),
            area_px=col("area_px"),
            radius_px=col("radius_px"),
            roundness=col("roundness"),
            peak=col("peak"),
            merged=_arr(d.get("merged") or np.zeros(n, dtype=bool), np.bool_, ()),
            moments_px2=_arr(_none_to_nan(d.get("moments_px2") or np.full((n, 3), np.nan)), np.float64, (3,)),
            peak_count=_arr(d.get("peak_count") or np.zeros(n, dtype=np.int64), np.int64, ()),
        )

    def to_bytes(self) -> bytes:
        """Compact binary form for the hot path between processes or hosts (`from_bytes` reads it back).

        Little-endian: header `<iqqI` (camera_id, frame_index, t_ns, N), then format 1: float64 (6, N) columns
        x, y, area, radius, roundness, peak, then N bytes of `merged`; format 2 (written) adds float64 (3, N)
        `moments_px2` columns and N uint8 `peak_count` (capped at 255). The body's length tells the format, so
        format 1 bytes from an older node still read. Exact (no rounding), unlike `to_dict`."""
        n = len(self)
        body = np.empty(_BYTES_V2 * n, np.uint8)  # filled in place: one buffer, one tobytes
        first = body[: 48 * n].view("<f8").reshape(6, n)
        first[0:2] = self.xy_px.reshape(n, 2).T
        for row, col in enumerate((self.area_px, self.radius_px, self.roundness, self.peak), start=2):
            first[row] = col if col.size == n else np.nan
        body[48 * n : 49 * n] = self.merged if self.merged.size == n else 0
        second = body[49 * n : 73 * n].view("<f8").reshape(3, n)
        second[:] = self.moments_px2.reshape(n, 3).T if self.moments_px2.size == 3 * n else np.nan
        # capped to 0..255 (np.minimum/np.maximum: a third of np.clip's time on a few values)
        body[73 * n :] = np.minimum(np.maximum(self.peak_count, 0), 255) if self.peak_count.size == n else 0
        return _BLOBS_HEAD.pack(self.camera_id, self.frame_index, self.t_ns, n) + body.tobytes()

    @classmethod
    def from_bytes(cls, data: bytes | memoryview, offset: int = 0) -> Blobs2D:
        """Read `to_bytes` output (format 1 or 2) starting at `offset`; `ValueError` names what is short or
        wrong."""
        if len(data) - offset < _BLOBS_HEAD.size:
            raise ValueError(f"Blobs2D bytes: {len(data) - offset} bytes, shorter than the header")
        camera_id, frame_index, t_ns, n = _BLOBS_HEAD.unpack_from(data, offset)
        body = offset + _BLOBS_HEAD.size
        size = len(data) - body
        if size not in (_BYTES_V1 * n, _BYTES_V2 * n):
            raise ValueError(
                f"Blobs2D bytes: {n} blobs need {_BYTES_V2 * n} bytes after the header "
                f"({_BYTES_V1 * n} in format 1), got {size}"
            )
        first = np.frombuffer(data, dtype="<f8", count=6 * n, offset=body).reshape(6, n)
        xy, cols = first[0:2].T.astype(np.float64, order="C"), first[2:6].astype(np.float64)  # copies
        merged = np.frombuffer(data, dtype=np.uint8, count=n, offset=body + 48 * n).astype(bool)
        if n and size == _BYTES_V2 * n:
            moments = np.frombuffer(data, dtype="<f8", count=3 * n, offset=body + 49 * n).reshape(3, n)
            moments = moments.T.astype(np.float64, order="C")
            peaks = np.frombuffer(data, dtype=np.uint8, count=n, offset=body + 73 * n).astype(np.int64)
        else:  # format 1: no shape beyond the roundness
            moments, peaks = np.full((n, 3), np.nan), np.zeros(n, dtype=np.int64)
        return cls(
            camera_id, frame_index, t_ns, xy, cols[0], cols[1], cols[2], cols[3], merged, moments, peaks
        )


_BLOBS_HEAD = struct.Struct("<iqqI")
_BYTES_V1, _BYTES_V2 = 49, 74  # bytes per blob after the header: format 1 (no shape), format 2


@dataclass(frozen=True, eq=False)
class LocalTracks:
    """One subsystem's local 3D tracks for one frame set (paper §II: 2D position, 3D position, state).

    Rows are markers the subsystem tracks: `local_id` (M,), `global_id` (M,) (-1 until feedback names it),
    `state` (M, 2) left/right `TrackState`, `uv_px` (M, 2, 2) left/right distorted pixels (NaN if unseen),
    `p_mm` (M, 3) triangulated position whenever both cameras have a blob for the track and the rays
    meet (any state: right, new or occluded; NaN otherwise), `residual_mm` (M,) ray gap.
    """

    subsystem_id: int
    cameras: tuple[int, int]
    frame_index: int
    t_ns: int
    local_id: IntArray
    global_id: IntArray
    state: NDArray[np.int8]
    uv_px: FloatArray
    p_mm: FloatArray
    residual_mm: FloatArray

    def __len__(self) -> int:
        return int(self.local_id.shape[0])

    def to_dict(self) -> dict[str, Any]:
        return {
            "subsystem_id": self.subsystem_id,
            "cameras": list(self.cameras),
            "frame_index": self.frame_index,
            "t_ns": self.t_ns,
            "local_id": self.local_id.tolist(),
            "global_id": self.global_id.tolist(),
            "state": self.state.tolist(),
            "uv_px": _nan_to_none(np.round(self.uv_px, 4)),
            "p_mm": _nan_to_none(np.round(self.p_mm, 4)),
            "residual_mm": _nan_to_none(np.round(self.residual_mm, 4)),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> LocalTracks:
        a, b = d["cameras"]
        return cls(
            subsystem_id=int(d["subsystem_id"]),
            cameras=(int(a), int(b)),
            frame_index=int(d["frame_index"]),
            t_ns=int(d["t_ns"]),
            local_id=_arr(d["local_id"], np.int64, ()),
            global_id=_arr(d["global_id"], np.int64, ()),
            state=_arr(d["state"], np.int8, (2,)),
            uv_px=_arr(_none_to_nan(d["uv_px"]), np.float64, (2, 2)),
            p_mm=_arr(_none_to_nan(d["p_mm"]), np.float64, (3,)),
            residual_mm=_arr(_none_to_nan(d["residual_mm"]), np.float64, ()),
        )


@dataclass(frozen=True, eq=False)
class Feedback:
    """Fusion centre → one subsystem (paper Step 9): global IDs for its local tracks and fused positions.

    `local_id` (K,) ↔ `global_id` (K,); `p_mm` (K, 3) is the fused (or predicted) position the subsystem uses
    to carry an occluded track (class 5) or to confirm a new one (class 4).
    """

    subsystem_id: int
    frame_index: int
    local_id: IntArray
    global_id: IntArray
    p_mm: FloatArray

    def to_dict(self) -> dict[str, Any]:
        return {
            "subsystem_id": self.subsystem_id,
            "frame_index": self.frame_index,
            "local_id": self.local_id.tolist(),
            "global_id": self.global_id.tolist(),
            "p_mm": _nan_to_none(np.round(self.p_mm, 4)),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Feedback:
        return cls(
            subsystem_id=int(d["subsystem_id"]),
            frame_index=int(d["frame_index"]),
            local_id=_arr(d["local_id"], np.int64, ()),
            global_id=_arr(d["global_id"], np.int64, ()),
            p_mm=_arr(_none_to_nan(d["p_mm"]), np.float64, (3,)),
        )


@dataclass(frozen=True, eq=False)
class FusedFrame:
    """The fusion centre's output for one frame set: one row per global marker ID.

    With a marker count known in advance there are n rows every frame (rows with NaN `p_mm` are not acquired
    yet, or predicted past the mode's output horizon: the ID stays reserved for the marker's return); with n
    unknown (`nview`'s default) one row per marker output this frame, so the row count varies: match rows
    across frames by `ids`, never by position. `p_mm`, `v_mm_s`, `a_mm_s2` (n, 3) are the filter state (paper
    Eq. 1); `err_p_mm` (n, 3) is the predictive error Δp; `marker_class` (n,) the `MarkerClass` used this frame
    (0 = not yet acquired); `n_sources` (n,) how many local tracks or cameras were fused.
    Confidence, empty when the mode gives none (`paper`): `residual_px` (n,) the RMS reprojection residual of
    the views used (> 0 measured, 0 predicted, NaN not output); `camera_mask` (n,) bit c set when camera c (rig
    order) was used; `uncertain` (n,) the tracker chose between close hypotheses (a re-identification whose
    runner-up was nearly as good, or a marker sharing a merged blob): a moment a technician should check.
    `timestamps_ns` holds the pipeline stamps: exposure, grab, detected, fused, sent.
    """

    frame_index: int
    ids: IntArray
    labels: tuple[str, ...]
    p_mm: FloatArray
    v_mm_s: FloatArray
    a_mm_s2: FloatArray
    err_p_mm: FloatArray
    marker_class: NDArray[np.int8]
    n_sources: NDArray[np.int16]
    timestamps_ns: dict[str, int] = field(default_factory=dict)
    residual_px: FloatArray = field(default_factory=lambda: np.zeros(0))
    camera_mask: IntArray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    uncertain: NDArray[np.bool_] = field(default_factory=lambda: np.zeros(0, dtype=bool))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def with_labels(self, labels: tuple[str, ...]) -> FusedFrame:
        """This frame with `labels` replaced (the arrays shared, not copied): `dataclasses.replace` without
        re-running `__init__` (2-4 µs a frame set less for the labeller)."""
        out = object.__new__(FusedFrame)
        out.__dict__.update(self.__dict__)
        object.__setattr__(out, "labels", labels)
        return out

    @property
    def predicted(self) -> NDArray[np.bool_]:
        """Rows whose position is a prediction, not a measurement (class 3)."""
        return np.asarray(self.marker_class == MarkerClass.PREDICTED, dtype=np.bool_)

    def to_dict(self) -> dict[str, Any]:
        return {
            "frame_index": self.frame_index,
            "ids": self.ids.tolist(),
            "labels": list(self.labels),
            "p_mm": _nan_to_none(np.round(self.p_mm, 3)),
            "v_mm_s": _nan_to_none(np.round(self.v_mm_s, 2)),
            "a_mm_s2": _nan_to_none(np.round(self.a_mm_s2, 1)),
            "err_p_mm": _nan_to_none(np.round(self.err_p_mm, 3)),
            "marker_class": self.marker_class.tolist(),
            "n_sources": self.n_sources.tolist(),
            "timestamps_ns": dict(self.timestamps_ns),
            "residual_px": _nan_to_none(np.round(self.residual_px, 4)),
            "camera_mask": self.camera_mask.tolist(),
            "uncertain": self.uncertain.astype(bool).tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> FusedFrame:
        return cls(
            frame_index=int(d["frame_index"]),
            ids=_arr(d["ids"], np.int64, ()),
            labels=tuple(d["labels"]),
            p_mm=_arr(_none_to_nan(d["p_mm"]), np.float64, (3,)),
            v_mm_s=_arr(_none_to_nan(d["v_mm_s"]), np.float64, (3,)),
            a_mm_s2=_arr(_none_to_nan(d["a_mm_s2"]), np.float64, (3,)),
            err_p_mm=_arr(_none_to_nan(d["err_p_mm"]), np.float64, (3,)),
            marker_class=_arr(d["marker_class"], np.int8, ()),
            n_sources=_arr(d["n_sources"], np.int16, ()),
            timestamps_ns={str(k): int(v) for k, v in dict(d.get("timestamps_ns", {})).items()},
            residual_px=_arr(_none_to_nan(d.get("residual_px", [])), np.float64, ()),
            camera_mask=_arr(d.get("camera_mask", []), np.int64, ()),
            uncertain=_arr(d.get("uncertain", []), np.bool_, ()),
        )


class BodyStatus(IntEnum):
    """How a rigid body's pose of one frame was obtained (`fusion.rigid`)."""

    LOST = 0  # not found and no longer predicted: the pose is NaN
    MEASURED = 1  # fitted to ≥ 3 of its markers this frame
    PREDICTED = 2  # fewer than 3 markers this frame: the SE(3) filter's constant-velocity prediction


@dataclass(frozen=True, eq=False)
class RigidBodyPose:
    """One rigid body's 6-DOF pose for one frame set (`fusion.rigid.RigidBodyTracker`).

    The pose maps the body frame to the world: p_world = R(q) · p_body + `p_mm`. `q_xyzw` (4,) is the unit
    quaternion of R in (x, y, z, w) order (scalar last, Hamilton, as ROS and Foxglove), w ≥ 0. `v_mm_s` (3,)
    and `w_rad_s` (3,) are the filter's linear and angular (world frame) velocities. `rms_mm` is the RMS
    residual of the markers used (NaN unless measured); `marker_ids` (k,) the fused marker IDs used and
    `body_markers` (k,) which of the definition's markers each one is. NaN everywhere when `LOST`.
    """

    name: str
    frame_index: int
    t_ns: int
    status: BodyStatus
    p_mm: FloatArray
    q_xyzw: FloatArray
    v_mm_s: FloatArray
    w_rad_s: FloatArray
    rms_mm: float
    marker_ids: IntArray
    body_markers: IntArray

    @property
    def measured(self) -> bool:
        return self.status == BodyStatus.MEASURED

    def to_dict(self) -> dict[str, Any]:
        rms = round(self.rms_mm, 4) if math.isfinite(self.rms_mm) else None
        return {
            "name": self.name,
            "frame_index": self.frame_index,
            "t_ns": self.t_ns,
            "status": int(self.status),
            "p_mm": _nan_to_none(np.round(self.p_mm, 4)),
            "q_xyzw": _nan_to_none(np.round(self.q_xyzw, 7)),
            "v_mm_s": _nan_to_none(np.round(self.v_mm_s, 2)),
            "w_rad_s": _nan_to_none(np.round(self.w_rad_s, 4)),
            "rms_mm": rms,
            "marker_ids": self.marker_ids.tolist(),
            "body_markers": self.body_markers.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> RigidBodyPose:
        rms = d.get("rms_mm")
        return cls(
            name=str(d["name"]),
            frame_index=int(d["frame_index"]),
            t_ns=int(d["t_ns"]),
            status=BodyStatus(int(d["status"])),
            p_mm=np.asarray(_none_to_nan(d["p_mm"]), dtype=np.float64).reshape(3),
            q_xyzw=np.asarray(_none_to_nan(d["q_xyzw"]), dtype=np.float64).reshape(4),
            v_mm_s=np.asarray(_none_to_nan(d["v_mm_s"]), dtype=np.float64).reshape(3),
            w_rad_s=np.asarray(_none_to_nan(d["w_rad_s"]), dtype=np.float64).reshape(3),
            rms_mm=math.nan if rms is None else float(rms),
            marker_ids=_arr(d.get("marker_ids", []), np.int64, ()),
            body_markers=_arr(d.get("body_markers", []), np.int64, ()),
        )
