"""Setting the floor with the L-frame on a running rig: record the next frame sets while the L-frame lies on the
floor, find its static markers in 3D, move the rig so the floor is z = 0 (the rig's up axis) with the L's corner
at the origin, and make that rig live.

Owns `GroundService` and its snapshot `GroundStatus`. `add_frameset` is a pipeline frame-set observer (the fusion
thread); `start` and `status` are called by HTTP handlers. The solve is small (a few triangulations) and runs
in the fusion thread once the frames are in. NOT here: the geometry (`calibration.ground`), where the rig goes
(the `on_apply` callback the composition root gives, the same as the wand calibration's), HTTP (`web`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

from calibration.ground import LFrameSpec, lframe_points, set_ground
from mvcap.errors import ConflictError, MvcapError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D

log = logging.getLogger(__name__)

GroundState = Literal["idle", "recording", "done", "failed"]


@dataclass(frozen=True)
class GroundStatus:
    """Where setting the floor is, and what it found."""

    state: GroundState
    frames: int
    target_frames: int
    message: str
    markers_mm: tuple[tuple[float, float, float], ...] = ()
    fit_mm: float | None = None
    rotation_deg: float | None = None


class GroundService:
    """`rig()` gives the rig in use when the frames are in; `on_apply(rig)` makes the moved rig live."""

    def __init__(self, rig: Callable[[], Rig], on_apply: Callable[[Rig], None]) -> None:
        self._rig = rig
        self._on_apply = on_apply
        self._lock = threading.Lock()
        self._status = GroundStatus("idle", 0, 0, "lay the L-frame on the floor, then set the floor")
        self._sets: list[Sequence[Blobs2D]] = []
        self._spec = LFrameSpec()

    def start(self, frames: int = 30, spec: LFrameSpec | None = None) -> GroundStatus:
        with self._lock:
            if self._status.state == "recording":
                raise ConflictError("already recording the L-frame; wait for it to finish")
            self._sets, self._spec = [], spec or LFrameSpec()
            self._status = GroundStatus("recording", 0, frames, "recording the L-frame: keep it still")
        return self.status()

    def status(self) -> GroundStatus:
        with self._lock:
            return self._status

    def add_frameset(self, blobs: Sequence[Blobs2D]) -> None:
        """Pipeline observer: one frame set's blobs. Ignored unless recording."""
        if self._status.state != "recording":
            return
        with self._lock:
            self._sets.append(tuple(blobs))
            target = self._status.target_frames
            self._status = GroundStatus("recording", len(self._sets), target, self._status.message)
            if len(self._sets) < target:
                return
            sets, spec = self._sets, self._spec
            self._sets = []
        self._solve(sets, spec)

    def _solve(self, sets: Sequence[Sequence[Blobs2D]], spec: LFrameSpec) -> None:
        try:
            rig = self._rig()
            points = lframe_points(rig, sets)
            moved, summary = set_ground(rig, points, spec)
            self._on_apply(moved)
        except MvcapError as err:
            log.warning("setting the floor failed: %s", err)
            with self._lock:
                self._status = GroundStatus("failed", len(sets), len(sets), f"failed: {err}")
            return
        pts = tuple((float(x), float(y), float(z)) for x, y, z in summary["lframe_markers_mm"])  # type: ignore[attr-defined]
        with self._lock:
            self._status = GroundStatus(
                "done",
                len(sets),
                len(sets),
                f"floor set from {len(pts)} L-frame markers; the moved rig is live",
                pts,
                float(summary["lframe_fit_mm"]),  # type: ignore[arg-type]
                float(summary["rotation_applied_deg"]),  # type: ignore[arg-type]
            )
        log.info("floor set from the L-frame (fit %.2f mm)", summary["lframe_fit_mm"])
