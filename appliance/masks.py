"""Reflection masks: per camera, discs of the image that blob detection ignores (a shiny screw, a lamp's glint).

Owns `MaskSet` (the masks in force, read by every detector on each frame, with change listeners for the
capture nodes), `find_static_blobs` (the blobs of N frames that stay put, as dilated discs), `MaskService`
(what the REST API calls: list, set, clear, learn "static reflections" from the next N frame sets with the volume
empty, save to the state folder's `masks.json`) and its frozen snapshots. Masks start from the config's
`[[cameras]] mask_px`, then the state file (the last saved masks) replaces them.
NOT here: applying a mask to pixels (`mvcap.detection.ReflectionMask`), sending masks to capture nodes
(`appliance.nodes`), HTTP (`web.routers.masks`).
"""

from __future__ import annotations

import json
import logging
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np

from mvcap.detection import ReflectionMask
from mvcap.errors import ConfigError, ConflictError, NotFoundError
from mvcap.geometry import FloatArray, Rig
from mvcap.messages import Blobs2D

log = logging.getLogger(__name__)

STATE_FILE = "masks.json"
"""The saved masks, in the state folder."""
MAX_DISCS = 512
"""Discs one camera's mask may hold."""

Disc = tuple[float, float, float]
"""x, y, radius of one masked disc, distorted pixels."""


class MaskSet:
    """The masks in force, one per camera index (None = none). Thread-safe: replacing a camera's mask is one
    list store, read lock-free by the detectors; listeners hear `(camera_index, discs)` after a change."""

    def __init__(self, n_cameras: int, initial: Sequence[Sequence[Disc]] = ()) -> None:
        self._discs: list[tuple[Disc, ...]] = [()] * n_cameras
        self._masks: list[ReflectionMask | None] = [None] * n_cameras
        self._listeners: list[Callable[[int, tuple[Disc, ...]], None]] = []
        for i, discs in enumerate(initial):
            self._store(i, discs)

    def __len__(self) -> int:
        return len(self._discs)

    def _store(self, i: int, discs: Sequence[Disc]) -> tuple[Disc, ...]:
        clean = tuple((float(x), float(y), float(r)) for x, y, r in discs)
        mask = ReflectionMask(clean) if clean else None
        self._discs[i], self._masks[i] = clean, mask
        return clean

    def get(self, i: int) -> ReflectionMask | None:
        """The mask of camera index `i` (what a detector passes to `detect_blobs`)."""
        return self._masks[i] if 0 <= i < len(self._masks) else None

    def discs(self, i: int) -> tuple[Disc, ...]:
        return self._discs[i]

    def set(self, i: int, discs: Sequence[Disc]) -> tuple[Disc, ...]:
        clean = self._store(i, discs)
        for listener in list(self._listeners):
            listener(i, clean)
        return clean

    def on_change(self, listener: Callable[[int, tuple[Disc, ...]], None]) -> None:
        self._listeners.append(listener)


def find_static_blobs(
    frames: Sequence[tuple[FloatArray, FloatArray]],
    min_fraction: float = 0.8,
    tolerance_px: float = 1.5,
    margin_px: float = 3.0,
) -> list[Disc]:
    """Discs around the blobs that stay put over one camera's frames, each `(xy_px (N, 2), radius_px (N,))`.

    A blob stays put when one lies within `tolerance_px` of the same place in at least `min_fraction` of the
    frames (a marker moving through the view does not). Its disc: the place's mean, radius the largest blob
    radius seen there plus `tolerance_px` and `margin_px` (the dilation).
    """
    if not frames:
        return []
    sums = np.zeros((0, 2))
    counts = np.zeros(0)
    rmax = np.zeros(0)
    for xy, radius in frames:
        xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
        radius = np.asarray(radius, dtype=np.float64).reshape(-1)
        if radius.size != len(xy):
            radius = np.full(len(xy), 2.0)
        hit = np.zeros(len(counts), dtype=bool)
        for p, r in zip(xy, radius, strict=True):
            if len(counts):
                d = np.hypot(*(sums / counts[:, None] - p).T)
                d[hit] = np.inf  # one blob per place per frame
                k = int(np.argmin(d))
                if d[k] <= tolerance_px:
                    sums[k] += p
                    counts[k] += 1
                    rmax[k] = max(rmax[k], r)
                    hit[k] = True
                    continue
            sums, counts, rmax = np.vstack([sums, p]), np.append(counts, 1.0), np.append(rmax, r)
            hit = np.append(hit, True)
    keep = counts >= min_fraction * len(frames)
    centres = sums[keep] / counts[keep, None]
    radii = rmax[keep] + tolerance_px + margin_px
    return [(float(x), float(y), float(r)) for (x, y), r in zip(centres, radii, strict=True)]


LearnState = Literal["idle", "learning", "done"]


@dataclass(frozen=True)
class CameraMask:
    """One camera's mask."""

    camera: int
    name: str
    discs_px: tuple[Disc, ...]


@dataclass(frozen=True)
class MaskLearning:
    """Where learning the static reflections is: state, frame sets seen of those asked for, discs found."""

    state: LearnState
    frames: int
    target_frames: int
    margin_px: float
    found: int
    message: str


@dataclass(frozen=True)
class MasksSnapshot:
    """Every camera's mask and the learning's state."""

    cameras: tuple[CameraMask, ...]
    learning: MaskLearning
    saved_to: str | None


class MaskService:
    """The reflection masks of a running rig. `add_frameset` is a pipeline frame-set observer (the fusion
    thread); the other methods are called by HTTP handlers. `state_file`: where `save` writes (None = nowhere)."""

    def __init__(self, masks: MaskSet, rig: Rig, state_file: Path | None = None) -> None:
        if len(masks) != len(rig):
            raise ConfigError(f"masks: {len(masks)} cameras, but the rig {rig.name} has {len(rig)}")
        self._masks = masks
        self._names = [c.name for c in rig.cameras]
        self._index = {c.id: i for i, c in enumerate(rig.cameras)}
        self._state_file = state_file
        self._lock = threading.Lock()
        self._state: LearnState = "idle"
        self._target = 0
        self._margin_px = 3.0
        self._frames: list[list[tuple[FloatArray, FloatArray]]] = [[] for _ in range(len(masks))]
        self._sets = 0
        self._found = 0
        self._message = "idle"

    # -- reading -------------------------------------------------------------------------------------------
    def _camera(self, i: int) -> int:
        if not 0 <= i < len(self._masks):
            raise NotFoundError(f"no camera {i}; cameras are 0..{len(self._masks) - 1}")
        return i

    def snapshot(self) -> MasksSnapshot:
        cams = tuple(CameraMask(i, self._names[i], self._masks.discs(i)) for i in range(len(self._masks)))
        with self._lock:
            learning = MaskLearning(
                self._state, self._sets, self._target, self._margin_px, self._found, self._message
            )
        saved = str(self._state_file) if self._state_file is not None and self._state_file.exists() else None
        return MasksSnapshot(cams, learning, saved)

    def camera(self, i: int) -> CameraMask:
        i = self._camera(i)
        return CameraMask(i, self._names[i], self._masks.discs(i))

    # -- editing -------------------------------------------------------------------------------------------
    def set(self, i: int, discs: Sequence[Disc]) -> CameraMask:
        """Replace camera `i`'s mask (an edit from the page); [] clears it."""
        i = self._camera(i)
        if len(discs) > MAX_DISCS:
            raise ConfigError(f"camera {i} mask: {len(discs)} discs; at most {MAX_DISCS}")
        self._masks.set(i, discs)
        log.info("camera %d mask: %d discs", i, len(discs))
        return self.camera(i)

    def clear(self, i: int) -> CameraMask:
        return self.set(i, [])

    # -- learning ------------------------------------------------------------------------------------------
    def learn(self, frames: int = 60, margin_px: float = 3.0) -> MaskLearning:
        """Record the next `frames` frame sets (the volume empty of markers) and mask, in every camera, each blob
        that stays put, dilated by `margin_px`; added to the masks in force (already masked blobs are gone)."""
        with self._lock:
            if self._state == "learning":
                raise ConflictError("already learning the static reflections; wait for it to finish")
            self._state, self._target, self._margin_px = "learning", frames, margin_px
            self._frames, self._sets, self._found = [[] for _ in range(len(self._masks))], 0, 0
            self._message = f"recording {frames} frame sets: keep the volume empty"
        log.info("learning static reflections over %d frame sets", frames)
        return self.snapshot().learning

    def add_frameset(self, blobs: Sequence[Blobs2D]) -> None:
        """Pipeline observer: one frame set's blobs (a camera missing from an incomplete set is not counted for
        that set). Ignored unless learning."""
        if self._state != "learning":
            return
        with self._lock:
            if not self._learning():
                return
            for b in blobs:
                i = self._index.get(b.camera_id)
                if i is not None:
                    self._frames[i].append((b.xy_px, b.radius_px))
            self._sets += 1
            if self._sets < self._target:
                return
            frames, margin = self._frames, self._margin_px
        self._finish(frames, margin)

    def _learning(self) -> bool:
        return self._state == "learning"

    def _finish(self, frames: list[list[tuple[FloatArray, FloatArray]]], margin_px: float) -> None:
        """`frames`: per camera, its blobs in each frame set it was in."""
        found = 0
        for i in range(len(self._masks)):
            discs = find_static_blobs(frames[i], margin_px=margin_px)
            if discs:
                self._masks.set(i, [*self._masks.discs(i), *discs][:MAX_DISCS])
                found += len(discs)
        with self._lock:
            self._state, self._found = "done", found
            self._message = f"masked {found} static reflections over {self._sets} frame sets"
        log.info("static reflections: %d discs masked", found)

    # -- persistence ---------------------------------------------------------------------------------------
    def save(self) -> MasksSnapshot:
        """Write every camera's mask to the state file (loaded at the next start over the config's)."""
        if self._state_file is None:
            raise ConfigError("masks: no state folder to save to; set recording.state_folder")
        doc = {
            "format": "mvcap-masks",
            "cameras": [
                {"camera": i, "name": self._names[i], "discs_px": [list(d) for d in self._masks.discs(i)]}
                for i in range(len(self._masks))
            ],
        }
        try:
            self._state_file.parent.mkdir(parents=True, exist_ok=True)
            tmp = self._state_file.with_suffix(".tmp")
            tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
            tmp.replace(self._state_file)
        except OSError as err:
            raise ConfigError(f"masks: cannot write {self._state_file} ({err.strerror or err})") from err
        return self.snapshot()


def load_saved_masks(path: Path, n_cameras: int) -> list[list[Disc]] | None:
    """The masks a `save` wrote, one list per camera index, or None when there is no such file."""
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        out: list[list[Disc]] = [[] for _ in range(n_cameras)]
        for cam in doc["cameras"]:
            i = int(cam["camera"])
            if 0 <= i < n_cameras:
                out[i] = [(float(x), float(y), float(r)) for x, y, r in cam["discs_px"]]
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(f"{path}: not a mask file mvcap wrote ({err}); delete it or fix it") from err
    return out
