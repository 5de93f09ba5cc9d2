"""The synthetic (and replayed) world that the mock cameras render: marker trajectories over time, and the rig.

Owns `Scene`, the scene registry (`get_scene("walk")`, `get_scene("c3d:PATH")`) and `resolve_rig(spec, scene)`,
the rig a config names (a preset placed around the scene, or a rig JSON file) for every camera, real or mock.
Scene generators live in their own modules and register a factory here. Not here: rendering pixels
(`drivers.mock`), cameras and rigs themselves (`mvcap.geometry`), the presets (`mvcap.presets`).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError
from mvcap.geometry import Rig
from mvcap.presets import PRESETS, make_preset
from mvcap.rigfile import load_rig

FloatArray = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Scene:
    """Marker trajectories: `positions_mm` (F, M, 3), NaN = the marker is missing in that frame.

    `normals` (F, M, 3) optional unit vectors the markers face (for "faces away" occlusion); `body_axis_mm`
    (F, 2, 3) optional bottom/top of the body's occluding capsule of `body_radius_mm`; `hidden` maps a
    (marker index, camera name) to the [start, stop) frame ranges in which that camera cannot see it
    (scripted occlusion, e.g. the paper scene). `up_axis` is the world's up; all coordinates are mm.
    `capsules_mm` (F, K, 2, 3) optional further occluding capsules (limbs, head) with radii `capsule_radii_mm`
    (K,), for scenes that know their body (the procedural actor).
    """

    name: str
    rate_hz: float
    positions_mm: FloatArray
    labels: tuple[str, ...]
    marker_diameter_mm: float = 25.0
    up_axis: str = "z"
    normals: FloatArray | None = None
    body_axis_mm: FloatArray | None = None
    body_radius_mm: float = 0.0
    hidden: dict[tuple[int, str], tuple[tuple[int, int], ...]] = field(default_factory=dict)
    capsules_mm: FloatArray | None = None
    capsule_radii_mm: FloatArray | None = None
    meta: dict[str, object] = field(default_factory=dict)

    @property
    def n_frames(self) -> int:
        return int(self.positions_mm.shape[0])

    @property
    def n_markers(self) -> int:
        return int(self.positions_mm.shape[1])

    def bbox_mm(self) -> tuple[FloatArray, FloatArray]:
        """Axis-aligned bounds of every present sample: (min (3,), max (3,))."""
        flat = self.positions_mm.reshape(-1, 3)
        flat = flat[np.all(np.isfinite(flat), axis=1)]
        if flat.size == 0:
            raise ConfigError(f"scene {self.name}: has no present marker samples")
        return flat.min(axis=0), flat.max(axis=0)


SceneFactory = Callable[[str, int], Scene]
"""factory(argument, seed) -> Scene; `argument` is what follows "name:" in the spec ("" if none)."""
RateSceneFactory = Callable[[str, int, float], Scene]
"""factory(argument, seed, rate_hz) -> the scene sampled at `rate_hz` (a procedural motion)."""

_REGISTRY: dict[str, SceneFactory] = {}
_AT_RATE: dict[str, RateSceneFactory] = {}


def register_scene(name: str, factory: SceneFactory, at_rate: RateSceneFactory | None = None) -> None:
    """`at_rate`: the same scene sampled at any rate, for a procedural motion (`get_scene(..., rate_hz=)`)."""
    _REGISTRY[name] = factory
    if at_rate is not None:
        _AT_RATE[name] = at_rate


def get_scene(spec: str, seed: int = 0, rate_hz: float | None = None) -> Scene:
    """Build a scene from a spec: `walk`, `paper`, `c3d:PATH`, `trc:PATH`, `subject:PATH?scale=S&start=F`, ...

    With `rate_hz`, a procedural scene (`walk`, `walk+prop`) is sampled at that rate, as a camera at that rate
    sees it: at 240 Hz the actor moves every frame rather than holding each of its 120 Hz frames twice (a
    stop-and-go that no marker does). Recorded scenes keep their own rate (a camera shows the nearest frame)."""
    _load_builtin()
    name, _, arg = spec.partition(":")
    if rate_hz is not None and name in _AT_RATE:
        return _AT_RATE[name](arg, seed, rate_hz)
    factory = _REGISTRY.get(name)
    if factory is None:
        raise ConfigError(
            f"unknown scene {spec!r}; choose one of {', '.join(sorted(_REGISTRY))} (or c3d:PATH, trc:PATH)"
        )
    return factory(arg, seed)


def resolve_rig(rig_spec: str, scene: Scene) -> Rig:
    """The rig a scene is filmed with: a preset name (`mvcap.presets`) or a rig JSON path.

    Presets are placed around the motion's bounding box for scenes from files (`c3d:`, `trc:`), whose
    coordinates are the file's own; procedural scenes use the preset's default volume.
    """
    if rig_spec in PRESETS:
        if scene.name.startswith(("c3d:", "trc:")):
            up = scene.up_axis if scene.up_axis in ("x", "y", "z") else "z"
            return make_preset(rig_spec, *scene.bbox_mm(), up_axis=up)  # type: ignore[arg-type]
        return make_preset(rig_spec)
    if not rig_spec.endswith(".json") and not Path(rig_spec).exists():
        raise ConfigError(f"rig {rig_spec!r}: not a preset ({', '.join(PRESETS)}) nor a rig JSON file")
    return load_rig(rig_spec)


def _load_builtin() -> None:
    # Imported lazily so that `mvcap.world` stays cheap and free of import cycles.
    import importlib

    for module in (
        "mvcap.world.actor",
        "mvcap.world.hard",
        "mvcap.world.files",
        "mvcap.world.calibration_scenes",
        "mvcap.world.bodies",
        "mvcap.world.subjects",
    ):
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise
