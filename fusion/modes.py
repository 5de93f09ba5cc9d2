"""Fusion modes: the pluggable strategy of the fusion centre, and their registry.

A mode turns the local tracks of every binocular subsystem (one `LocalTracks` message each) into one
`FusedFrame` of the n known markers, plus one `Feedback` per subsystem (paper Step 9). The interface is the
plain serialisable messages, so a mode can run apart from the subsystems. Modes register a factory by name;
`paper` (faithful to Zheng et al., `fusion.paper`) and `nview` (N-view triangulation from every camera's blobs,
`fusion.nview`) are built in. A `BlobFusionMode` takes every camera's `Blobs2D` instead, and one that sets
`uses_local_tracks = False` (nview) needs no subsystems at all.

Not here: 2D tracking and stereo matching (`fusion.subsystem`), running a frame end to end (`fusion.tracker`).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D, Feedback, FusedFrame, LocalTracks


class FusionMode(Protocol):
    """One fusion strategy. `fuse` is called once per frame set, in frame order."""

    name: str

    def fuse(
        self, local: Sequence[LocalTracks], frame_index: int, t_ns: int
    ) -> tuple[FusedFrame, list[Feedback]]:
        """Fuse one frame set's local tracks into the n global markers; return the frame and the feedback."""
        ...

    def reset(self) -> None:
        """Forget every marker (a new take)."""
        ...

    def stats(self) -> dict[str, Any]:
        """Counters of the last frame (JSON-safe), for the timing/diagnostics channel."""
        ...


class BlobFusionMode(FusionMode, Protocol):
    """A mode that also takes every camera's raw blobs (`uses_blobs = True`, e.g. `nview`).

    `fusion.tracker.Tracker` passes `blobs` (one `Blobs2D` per rig camera, in rig order) and `norm` (their
    undistorted normalised coordinates, (N_c, 2) each) as keywords; modes without the flag never see them.
    A mode that fuses from the blobs alone sets `uses_local_tracks = False`: the tracker then runs no binocular
    subsystem, passes `local=[]` and applies no feedback. A mode without the attribute counts as True.
    """

    uses_blobs: bool
    uses_local_tracks: bool

    def fuse(
        self,
        local: Sequence[LocalTracks],
        frame_index: int,
        t_ns: int,
        *,
        blobs: Sequence[Blobs2D] | None = None,
        norm: Sequence[NDArray[np.float64]] | None = None,
    ) -> tuple[FusedFrame, list[Feedback]]: ...


ModeFactory = Callable[..., FusionMode]
"""factory(rig=Rig, labels=Sequence[str], rate_hz=float, marker_diameter_mm=float, **config) -> FusionMode."""

_REGISTRY: dict[str, ModeFactory] = {}
_BUILTIN = {"paper": "fusion.paper", "nview": "fusion.nview"}


def register_mode(name: str, factory: ModeFactory) -> None:
    _REGISTRY[name] = factory


def register_configured_mode(name: str, mode_cls: Callable[..., FusionMode], config_cls: type[Any]) -> None:
    """Register `mode_cls(rig, labels, rate_hz, marker_diameter_mm, config_cls(**options))` as mode `name`.

    `config_cls` is the mode's options dataclass; an option it does not know is a `ConfigError` naming it.
    """
    known = {f.name for f in dataclasses.fields(config_cls)}

    def factory(
        *, rig: Rig, labels: Sequence[str], rate_hz: float, marker_diameter_mm: float = 25.0, **config: Any
    ) -> FusionMode:
        unknown = sorted(set(config) - known)
        if unknown:
            raise ConfigError(f"{name} fusion: unknown option(s) {unknown}; known: {sorted(known)}")
        return mode_cls(rig, labels, rate_hz, marker_diameter_mm, config_cls(**config))

    register_mode(name, factory)


def mode_names() -> list[str]:
    for module in _BUILTIN.values():
        importlib.import_module(module)
    return sorted(_REGISTRY)


def get_mode(
    name: str,
    *,
    rig: Rig,
    labels: Sequence[str],
    rate_hz: float,
    marker_diameter_mm: float = 25.0,
    **config: Any,
) -> FusionMode:
    """Build fusion mode `name` for the rig and the n = len(labels) markers known in advance."""
    if name in _BUILTIN:
        importlib.import_module(_BUILTIN[name])
    factory = _REGISTRY.get(name)
    if factory is None:
        raise ConfigError(f"unknown fusion mode {name!r}; choose one of {', '.join(mode_names())}")
    return factory(rig=rig, labels=labels, rate_hz=rate_hz, marker_diameter_mm=marker_diameter_mm, **config)
