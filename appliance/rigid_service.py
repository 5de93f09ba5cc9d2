"""Rigid bodies in the appliance: the post-fusion stage, the definitions' files, and the REST service.

Owns `BodyStage` (the one place body tracking runs after fusion, for the live pipeline and offline retracking
alike: a lock around `fusion.rigid.RigidBodyTracker`, so a body defined over REST joins between two frame
sets), the definitions file (`load_definitions`, `save_definitions`: JSON, `"format": "mvcap-rigid-bodies"`),
`definitions_from_config` (`[[rigid_bodies]]`), `RigidBodyService` (`GET /api/v1/rigid-bodies`: definitions and
the latest poses; `POST`: a body from the markers now inside a sphere, saved in the state folder's
`rigid-bodies.json` and tracked from the next frame set) and its frozen snapshots.
NOT here: the tracking itself (`fusion.rigid`), HTTP (`web.routers.rigid_bodies`), MCAP (`appliance.recording`).
"""

from __future__ import annotations

import json
import logging
import math
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from fusion.rigid import RigidBodyDefinition, RigidBodyTracker, define_body, similar_bodies
from mvcap.errors import ConfigError, ConflictError, DataFileError, NotFoundError
from mvcap.messages import FusedFrame, MarkerClass, RigidBodyPose

if TYPE_CHECKING:
    from appliance.config import AppConfig
    from appliance.pipeline import Pipeline

log = logging.getLogger(__name__)

FILE_FORMAT = "mvcap-rigid-bodies"
FILE_VERSION = 1
STATE_FILE = "rigid-bodies.json"


def load_definitions(path: str | Path) -> list[RigidBodyDefinition]:
    """The bodies of a definitions file (`save_definitions`); `DataFileError` names the file and the problem."""
    p = Path(path)
    try:
        raw = json.loads(p.read_text(encoding="utf-8"))
    except OSError as err:
        raise DataFileError(p, f"cannot read the rigid-body file ({err.strerror or err})") from err
    except ValueError as err:
        raise DataFileError(p, f"not JSON ({err})") from err
    if (
        not isinstance(raw, dict)
        or raw.get("format") != FILE_FORMAT
        or not isinstance(raw.get("bodies"), list)
    ):
        raise DataFileError(p, f'not a rigid-body file (needs "format": "{FILE_FORMAT}" and a "bodies" list)')
    try:
        return [RigidBodyDefinition.from_dict(d) for d in raw["bodies"]]
    except ConfigError as err:
        raise DataFileError(p, str(err)) from err


def save_definitions(path: str | Path, bodies: Sequence[RigidBodyDefinition]) -> None:
    p = Path(path)
    doc = {"format": FILE_FORMAT, "schema_version": FILE_VERSION, "bodies": [b.to_dict() for b in bodies]}
    try:
        p.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    except OSError as err:
        raise DataFileError(p, f"cannot write the rigid-body file ({err.strerror or err})") from err


def definitions_from_config(config: AppConfig) -> list[RigidBodyDefinition]:
    """The config's `[[rigid_bodies]]`."""
    return [
        RigidBodyDefinition(
            b.name, np.asarray(b.markers_mm, dtype=np.float64), tuple(b.marker_labels), b.origin
        )
        for b in config.rigid_bodies
    ]


def toml_block(body: RigidBodyDefinition) -> str:
    """A `[[rigid_bodies]]` table for the appliance config (what `mvcap rigidbody define --config` appends)."""
    rows = ", ".join("[" + ", ".join(f"{v:.4f}" for v in row) + "]" for row in body.markers_mm.tolist())
    labels = ", ".join(json.dumps(s) for s in body.marker_labels)
    return (
        f"\n[[rigid_bodies]]\nname = {json.dumps(body.name)}\nmarkers_mm = [{rows}]\n"
        f"marker_labels = [{labels}]\norigin = {json.dumps(body.origin)}\n"
    )


class BodyStage:
    """Body tracking after fusion, one per pipeline (live) or per offline run: `step` in the fusion thread,
    `set_bodies` from any thread (applied before the next `step`)."""

    def __init__(self, bodies: Sequence[RigidBodyDefinition] = (), rate_hz: float = 120.0) -> None:
        self._tracker = RigidBodyTracker(bodies, rate_hz)
        self._lock = threading.Lock()

    @property
    def bodies(self) -> tuple[RigidBodyDefinition, ...]:
        return self._tracker.bodies

    def set_bodies(self, bodies: Sequence[RigidBodyDefinition]) -> None:
        with self._lock:
            self._tracker.set_bodies(bodies)

    def step(self, fused: FusedFrame, t_ns: int) -> tuple[RigidBodyPose, ...]:
        """Every body's pose for this fused frame set (none when no body is defined)."""
        with self._lock:
            return self._tracker.step(fused, t_ns)

    def reset(self) -> None:
        with self._lock:
            self._tracker.reset()


def _vec(a: Any) -> tuple[float, ...] | None:
    values = [float(x) for x in np.asarray(a).tolist()]
    return tuple(values) if all(math.isfinite(v) for v in values) else None


@dataclass(frozen=True)
class RigidBodyInfo:
    """A body's definition: name, markers in the body frame (mm), their labels, where its origin is, and
    whether it came from the config or was defined over REST."""

    name: str
    markers_mm: tuple[tuple[float, ...], ...]
    marker_labels: tuple[str, ...]
    origin: str
    source: str

    @classmethod
    def of(cls, body: RigidBodyDefinition, source: str) -> RigidBodyInfo:
        rows = tuple(tuple(round(float(v), 4) for v in row) for row in body.markers_mm.tolist())
        return cls(body.name, rows, body.marker_labels, body.origin, source)


@dataclass(frozen=True)
class RigidBodyPoseInfo:
    """A body's latest pose: status (measured, predicted, lost), position mm, quaternion (x, y, z, w), velocity
    mm/s, angular velocity rad/s, RMS marker residual mm (None unless measured) and the fused marker IDs used."""

    name: str
    status: str
    p_mm: tuple[float, ...] | None
    q_xyzw: tuple[float, ...] | None
    v_mm_s: tuple[float, ...] | None
    w_rad_s: tuple[float, ...] | None
    rms_mm: float | None
    marker_ids: tuple[int, ...]

    @classmethod
    def of(cls, pose: RigidBodyPose) -> RigidBodyPoseInfo:
        rms = pose.rms_mm if math.isfinite(pose.rms_mm) else None
        return cls(
            pose.name, pose.status.name.lower(), _vec(pose.p_mm), _vec(pose.q_xyzw), _vec(pose.v_mm_s),
            _vec(pose.w_rad_s), rms, tuple(int(i) for i in pose.marker_ids.tolist()),
        )  # fmt: skip


@dataclass(frozen=True)
class RigidBodies:
    """The defined bodies and their poses in the latest fused frame (`frame` None before the first)."""

    frame: int | None
    definitions: tuple[RigidBodyInfo, ...]
    poses: tuple[RigidBodyPoseInfo, ...]


@dataclass(frozen=True)
class RigidBodyDefined:
    """A body just defined, and the warnings of `fusion.rigid.similar_bodies` that name it."""

    definition: RigidBodyInfo
    warnings: tuple[str, ...]


class RigidBodyService:
    """The rigid bodies of the running appliance: `[[rigid_bodies]]` of the config plus those defined over
    REST (kept in `store_path`, read back at the next start)."""

    def __init__(
        self,
        stage: BodyStage,
        pipeline: Pipeline,
        configured: Sequence[RigidBodyDefinition],
        store_path: Path,
    ) -> None:
        self._stage = stage
        self._pipeline = pipeline
        self._configured = list(configured)
        self._store_path = store_path
        self._defined: list[RigidBodyDefinition] = []
        self._lock = threading.Lock()
        if store_path.is_file():
            self._defined = load_definitions(store_path)
        clash = {b.name for b in self._configured} & {b.name for b in self._defined}
        if clash:
            raise ConfigError(
                f"{store_path}: defines {', '.join(sorted(clash))} again, already in the config's [[rigid_bodies]]; "
                "rename or delete one"
            )
        stage.set_bodies([*self._configured, *self._defined])
        for warning in similar_bodies(stage.bodies):
            log.warning("%s", warning)

    def snapshot(self) -> RigidBodies:
        live = self._pipeline.latest
        defs = [RigidBodyInfo.of(b, "config") for b in self._configured]
        defs += [RigidBodyInfo.of(b, "defined") for b in self._defined]
        if live is None:
            return RigidBodies(None, tuple(defs), ())
        return RigidBodies(live.frame_index, tuple(defs), tuple(RigidBodyPoseInfo.of(p) for p in live.bodies))

    def define_from_sphere(
        self, name: str, centre_mm: Sequence[float], radius_mm: float, origin_marker: int | None = None
    ) -> RigidBodyDefined:
        """A body from the measured markers of the latest fused frame inside the sphere (in ID order)."""
        live = self._pipeline.latest
        if live is None:
            raise NotFoundError("no fused frame yet; start capture first (POST /api/v1/capture/start)")
        f = live.fused
        ok = (
            np.isfinite(f.p_mm).all(axis=1)
            & (f.marker_class != MarkerClass.PREDICTED)
            & (f.marker_class != 0)
        )
        centre = np.asarray(centre_mm, dtype=np.float64)
        inside = ok & (np.linalg.norm(np.where(ok[:, None], f.p_mm, 0.0) - centre, axis=1) <= radius_mm)
        rows = np.flatnonzero(inside)
        rows = rows[np.argsort(f.ids[rows], kind="stable")]
        if rows.size < 3:  # what is in view now, not the request, is wrong: a conflict with the state (409)
            raise ConflictError(
                f"rigid body {name!r}: {rows.size} measured markers within {radius_mm:g} mm of {list(centre_mm)}, "
                "a body needs 3 or more; widen the sphere or move the body into view"
            )
        labels = [f.labels[i] if i < len(f.labels) else f"ID{int(f.ids[i])}" for i in rows.tolist()]
        try:
            body = define_body(name, f.p_mm[rows], labels, origin_marker)
        except ConfigError as err:  # a degenerate layout of the markers now in view
            raise ConflictError(str(err)) from err
        with self._lock:
            if name in {b.name for b in self._stage.bodies}:
                raise ConflictError(f"rigid body {name!r} already exists; choose another name")
            defined = [*self._defined, body]
            self._store_path.parent.mkdir(parents=True, exist_ok=True)
            save_definitions(self._store_path, defined)
            self._defined = defined
            everything = [*self._configured, *defined]
            self._stage.set_bodies(everything)
        warnings = tuple(w for w in similar_bodies(everything) if repr(name) in w)
        for w in warnings:
            log.warning("%s", w)
        log.info("rigid body %s defined from %d markers (IDs %s)", name, rows.size, f.ids[rows].tolist())
        return RigidBodyDefined(RigidBodyInfo.of(body, "defined"), warnings)


def define_from_take(
    take: str | Path, frame: int, marker_ids: Sequence[int], name: str, origin_marker: int | None = None
) -> RigidBodyDefinition:
    """A body from fused markers of a recording: the markers `marker_ids` (in that order) at frame `frame`.

    Raises `ConfigError` naming what is missing (the frame, an ID not measured there) and how to find it."""
    from appliance.recording import RecordingReader

    if len(marker_ids) < 3 or len(set(marker_ids)) != len(marker_ids):
        raise ConfigError(f"rigid body {name!r}: give 3 or more different marker IDs (--markers ID,ID,ID)")
    for f in RecordingReader(take).fused():
        if f.frame_index != frame:
            continue
        rows = {int(i): k for k, i in enumerate(f.ids.tolist())}
        ok = (
            np.isfinite(f.p_mm).all(axis=1)
            & (f.marker_class != MarkerClass.PREDICTED)
            & (f.marker_class != 0)
        )
        missing = [i for i in marker_ids if i not in rows or not ok[rows[i]]]
        if missing:
            measured = sorted(int(i) for i in f.ids[ok].tolist())
            raise ConfigError(
                f"{take}: frame {frame}: marker IDs {missing} are not measured there (measured: {measured}); "
                "choose another frame or IDs (`mvcap export --format csv` lists them)"
            )
        picked = [rows[i] for i in marker_ids]
        labels = [f.labels[k] if k < len(f.labels) else f"ID{marker_ids[j]}" for j, k in enumerate(picked)]
        return define_body(name, f.p_mm[picked], labels, origin_marker)
    raise ConfigError(f"{take}: has no fused frame {frame}; give a frame index the take holds (--frame N)")
