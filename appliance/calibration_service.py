"""The calibration service the REST API calls: capture a wand wave from live frame sets, solve it in the
background with progress, report, and apply the solved rig.

Owns `CalibrationService` and its frozen snapshots `CalibrationStatus` and `AppliedCalibration`. Thread-safe:
the pipeline thread feeds frame sets with `add_frameset` while HTTP handlers call `start_capture`,
`stop_capture`, `solve`, `status`, `report`, `apply`. The solve runs on one named worker thread
(`calibration-solve`). Not here: HTTP (`web`), the solvers (`calibration`), where the applied rig goes (the
`on_apply` callback given by the composition root: saved to the state folder, never among the takes
(`appliance.compose.applied_rig_path`), and fused from the next frame set).

State machine (`status().state`): idle → capturing (start_capture) → captured (stop_capture) → solving
(solve) → solved | failed. `apply()` is allowed in `solved`; `start_capture()` from any state but `solving`.

REST mapping (`web.routers.calibration`, one call each, all return `status()` unless said):
- POST /calibration/wand/start → `start_capture()`; POST /calibration/wand/stop → `stop_capture()`
- POST /calibration/wand/solve {use_initial_poses, refine_intrinsics} → `solve(...)` (returns at once)
- GET /calibration/status → `status()` (state, fraction 0–1, message, frames captured, wand frames, error)
- GET /calibration/coverage → `coverage()` (per camera: the image cells the wand visited, a heat map)
- GET /calibration/report → `report()` (the `calibration.report` JSON document, or None before a solve)
- POST /calibration/apply → `apply()` (calls `on_apply(rig)`, returns the rig's calibration summary)
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Literal, TypeAlias

import numpy as np

from calibration.bundle import BundleOptions
from calibration.report import QualityThresholds
from calibration.solve import WandCalibration, calibrate_wand
from calibration.wand import WandSpec, find_wand
from mvcap.errors import CalibrationError, MvcapError
from mvcap.geometry import FloatArray, Rig
from mvcap.messages import Blobs2D

log = logging.getLogger(__name__)

State = Literal["idle", "capturing", "captured", "solving", "solved", "failed"]

JsonValue: TypeAlias = "str | int | float | bool | list[JsonValue] | dict[str, JsonValue] | None"
JsonObject: TypeAlias = "dict[str, JsonValue]"
"""A JSON document (the calibration report, as `mvcap calibrate wand --report` also writes it)."""


@dataclass(frozen=True)
class CalibrationStatus:
    """Where the calibration is: state, progress of the current step, what the capture saw."""

    state: State
    fraction: float
    message: str
    framesets: int
    wand_frames: int
    per_camera_wand_frames: Mapping[str, int]
    error: str | None = None


COVERAGE_CELLS = (16, 10)
"""Columns and rows of the coverage grid laid over every camera's image."""


@dataclass(frozen=True)
class CameraCoverage:
    """Where in one camera's image the wand has been: wand markers per cell (rows of `columns` counts)."""

    name: str
    image_size: tuple[int, int]
    samples: int
    cells: tuple[tuple[int, ...], ...]
    fraction: float


@dataclass(frozen=True)
class CalibrationCoverage:
    """Every camera's coverage grid (`COVERAGE_CELLS`) of the wand capture in progress (or the last)."""

    columns: int
    rows: int
    cameras: tuple[CameraCoverage, ...]


@dataclass(frozen=True)
class AppliedCalibration:
    """The rig `apply()` made live and the calibration figures stored in its meta."""

    rig_name: str
    summary: JsonObject


class CalibrationService:
    """Wand calibration for a running rig. `rig` gives cameras and intrinsics (and the initial poses).

    `max_frames` bounds memory: beyond it, every other stored wand frame is dropped (the capture stays spread
    over the whole wave). `on_apply(rig)` is called by `apply()`, e.g. to save the rig file and reload fusion.
    """

    def __init__(
        self,
        rig: Rig,
        spec: WandSpec | None = None,
        on_apply: Callable[[Rig], None] | None = None,
        thresholds: QualityThresholds | None = None,
        max_frames: int = 3000,
    ) -> None:
        self._lock = threading.Lock()
        self._rig = rig
        self._spec = spec or WandSpec()
        self._on_apply = on_apply
        self._thresholds = thresholds
        self._max_frames = max_frames
        self._by_id = {cam.id: i for i, cam in enumerate(rig.cameras)}
        self._state: State = "idle"
        self._fraction, self._message = 0.0, "idle"
        self._error: str | None = None
        self._rows: list[FloatArray] = []
        self._framesets = 0
        self._cells = np.zeros((len(rig), COVERAGE_CELLS[1], COVERAGE_CELLS[0]), dtype=np.int64)
        self._result: WandCalibration | None = None
        self._thread: threading.Thread | None = None

    # -- capture --------------------------------------------------------------------------------------------
    def start_capture(self) -> CalibrationStatus:
        with self._lock:
            if self._state == "solving":
                raise CalibrationError("a solve is running; wait for it to finish before capturing again")
            self._rows, self._framesets, self._result = [], 0, None
            self._cells[:] = 0
            self._state, self._fraction, self._message, self._error = "capturing", 0.0, "wave the wand", None
        log.info("wand capture started")
        return self.status()

    def add_frameset(self, blobs: Sequence[Blobs2D]) -> None:
        """Feed one frame set (every camera's blobs of one trigger). Ignored unless capturing."""
        if self._state != "capturing":
            return
        n_cams, k = len(self._rig), self._spec.n_markers
        row = np.full((n_cams, k, 2), np.nan)
        for b in blobs:
            ci = self._by_id.get(b.camera_id)
            if ci is None:
                continue
            wand = find_wand(b.xy_px, self._spec, self._rig.cameras[ci])
            if wand is not None:
                row[ci] = wand
        with self._lock:
            if not self._capturing():
                return
            self._framesets += 1
            self._count_cells(row)
            if np.isfinite(row[:, 0, 0]).sum() >= 2:
                self._rows.append(row)
                if len(self._rows) > self._max_frames:
                    self._rows = self._rows[::2]

    def _count_cells(self, row: FloatArray) -> None:
        """Add the wand markers of one frame set (C, K, 2) to each camera's coverage grid."""
        cols, rows = COVERAGE_CELLS
        for ci in np.flatnonzero(np.isfinite(row[:, 0, 0])):
            w, h = self._rig.cameras[ci].image_size
            uv = row[ci]
            cx = np.clip((uv[:, 0] * cols / w).astype(int), 0, cols - 1)
            cy = np.clip((uv[:, 1] * rows / h).astype(int), 0, rows - 1)
            np.add.at(self._cells[ci], (cy, cx), 1)

    def coverage(self) -> CalibrationCoverage:
        """Per camera, the image cells the wand's markers visited during the capture (a heat map)."""
        cols, rows = COVERAGE_CELLS
        with self._lock:
            cells = self._cells.copy()
        cams = tuple(
            CameraCoverage(
                cam.name,
                (int(cam.image_size[0]), int(cam.image_size[1])),
                int(c.sum() // max(self._spec.n_markers, 1)),
                tuple(tuple(int(v) for v in r) for r in c),
                round(float((c > 0).mean()), 3),
            )
            for cam, c in zip(self._rig.cameras, cells, strict=True)
        )
        return CalibrationCoverage(cols, rows, cams)

    def stop_capture(self) -> CalibrationStatus:
        with self._lock:
            if self._state != "capturing":
                raise CalibrationError(f"not capturing (state {self._state}); start a capture first")
            self._state, self._message = "captured", f"{len(self._rows)} wand frames captured"
        return self.status()

    def _capturing(self) -> bool:
        return self._state == "capturing"

    # -- solve ----------------------------------------------------------------------------------------------
    def solve(self, use_initial_poses: bool = True, refine_intrinsics: bool = False) -> CalibrationStatus:
        """Start the solve on a worker thread and return at once; poll `status()`."""
        with self._lock:
            if self._state != "captured":
                raise CalibrationError(
                    f"nothing to solve (state {self._state}); capture a wand wave, then stop"
                )
            if not self._rows:
                raise CalibrationError(
                    "no frame showed the wand in two cameras; wave it where cameras overlap"
                )
            uv = np.stack(self._rows)
            self._state, self._fraction, self._message = "solving", 0.0, "starting"
        options = BundleOptions(refine_intrinsics=refine_intrinsics)
        self._thread = threading.Thread(
            target=self._solve_worker,
            args=(uv, use_initial_poses, options),
            name="calibration-solve",
            daemon=True,
        )
        self._thread.start()
        return self.status()

    def _set_progress(self, fraction: float, message: str) -> None:
        with self._lock:
            self._fraction, self._message = fraction, message

    def _solve_worker(self, uv: FloatArray, use_initial_poses: bool, options: BundleOptions) -> None:
        try:
            result = calibrate_wand(
                self._rig,
                uv,
                self._spec,
                use_initial_poses,
                options,
                self._thresholds,
                progress=self._set_progress,
            )
        except MvcapError as err:
            log.warning("calibration failed: %s", err)
            with self._lock:
                self._state, self._error, self._message = "failed", str(err), "failed"
            return
        with self._lock:
            self._result, self._state, self._fraction = result, "solved", 1.0
            self._message = f"solved: {result.report['status']}"
        log.info("calibration solved: %s", result.report["status"])

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until a running solve ends (for scripts and tests). True if no solve is running."""
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
            return not thread.is_alive()
        return True

    # -- results --------------------------------------------------------------------------------------------
    def status(self) -> CalibrationStatus:
        with self._lock:
            seen = np.zeros(len(self._rig), dtype=int)
            for row in self._rows:
                seen += np.isfinite(row[:, 0, 0])
            return CalibrationStatus(
                self._state,
                self._fraction,
                self._message,
                self._framesets,
                len(self._rows),
                {cam.name: int(n) for cam, n in zip(self._rig.cameras, seen, strict=True)},
                self._error,
            )

    def report(self) -> JsonObject | None:
        """The last solve's quality report (per camera, per pair, wand length, coverage, verdict), or None."""
        with self._lock:
            return None if self._result is None else self._result.report

    def apply(self) -> AppliedCalibration:
        """Make the solved rig the service's rig (the next solve starts from it) and hand it to `on_apply`."""
        with self._lock:
            if self._result is None or self._state != "solved":
                raise CalibrationError(f"no solved calibration to apply (state {self._state})")
            rig = self._result.rig
            self._rig = rig
        if self._on_apply is not None:
            self._on_apply(rig)
        log.info("calibration applied")
        summary = rig.meta.get("calibration", {})
        return AppliedCalibration(rig.name, dict(summary) if isinstance(summary, Mapping) else {})
