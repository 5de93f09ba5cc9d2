"""What the live appliance tracks: the rig, the marker labels and their diameter, and the rig in use.

Owns `TrackingSetup` (frozen: one rig, its labels, the marker diameter), `build_setup(config)` (the rig and
labels a config names, cut to the cameras it configures) and `ActiveSetup` (the setup in use, whose rig a
calibration replaces live; thread-safe). NOT here: the scene and rig catalogue (`mvcap.world`), the geometry
(`mvcap.geometry`), what the services do with the setup (`appliance.compose` wires them).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace

from appliance.config import AppConfig
from mvcap.errors import ConfigError
from mvcap.geometry import Rig


@dataclass(frozen=True)
class TrackingSetup:
    """What the pipeline tracks: the rig, the marker labels and their diameter."""

    rig: Rig
    labels: tuple[str, ...]
    marker_diameter_mm: float


def build_setup(config: AppConfig) -> TrackingSetup:
    """The rig (`mvcap.world.resolve_rig`: a preset placed around the scene, or a JSON file) and labels (config,
    else the scene's)."""
    from mvcap.world import get_scene, resolve_rig

    scene = get_scene(config.scene, config.seed)
    rig = resolve_rig(config.rig, scene)
    if len(rig.cameras) < len(config.cameras):
        raise ConfigError(
            f"config: cameras: {len(config.cameras)} cameras configured but rig {config.rig!r} has "
            f"{len(rig.cameras)}; remove cameras or use a rig with more"
        )
    n = len(config.cameras)
    if n < len(rig.cameras):  # fewer cameras configured: keep the subsystems among them
        pairs = tuple(p for p in rig.pairs if max(p) < n)
        rig = Rig(rig.cameras[:n], pairs, rig.name, rig.units, rig.up_axis, dict(rig.meta))
    labels = tuple(config.labels) if config.labels else tuple(scene.labels)
    return TrackingSetup(rig, labels, float(scene.marker_diameter_mm))


class ActiveSetup:
    """The setup in use. Readers take `current` once per question; `apply_rig` swaps the rig atomically."""

    def __init__(self, setup: TrackingSetup) -> None:
        self._lock = threading.Lock()
        self._setup = setup

    @property
    def current(self) -> TrackingSetup:
        with self._lock:
            return self._setup

    def apply_rig(self, rig: Rig) -> TrackingSetup:
        """Make `rig` the rig in use (same labels and marker diameter); returns the new setup."""
        with self._lock:
            self._setup = replace(self._setup, rig=rig)
            return self._setup
