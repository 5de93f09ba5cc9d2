"""Calibration scenes for the mock: a wand waved through the volume (`wand`) and an L-frame on the floor
(`lframe`). Registered with `mvcap.world.register_scene`; `get_scene` imports this module lazily.

`wand[:frames=N,rate=HZ,spacing=0/120/500]`: three (or more) collinear markers, centre on a smooth seeded
path through the paper's capture volume (±900 mm around the origin, 300–1600 mm high, Z up) and the wand
turning through all directions, so every camera of the `paper` and `ring` presets sees it from many angles.
Default 7200 frames at 120 Hz (one minute).

`lframe[:frames=N,long=600,short=400,mid=200,height=8]`: a static L-frame with its corner at the origin, the
long arm along +x and the short arm along +y, marker centres `height` mm above the floor z = 0; `mid` adds a
fourth marker on the long arm (0 = three markers). Labels: corner, long, short[, mid].

Not here: rendering (`drivers.mock`), solving calibrations (`calibration`).
"""

from __future__ import annotations

import numpy as np

from mvcap.errors import ConfigError
from mvcap.world import FloatArray, Scene, register_scene

WAND_SPACING_MM = (0.0, 120.0, 500.0)


def _options(name: str, arg: str, defaults: dict[str, str]) -> dict[str, str]:
    out = dict(defaults)
    for item in filter(None, arg.split(",")):
        key, sep, value = item.partition("=")
        if not sep or key not in defaults:
            raise ConfigError(
                f"scene {name}: bad option {item!r}; options are {', '.join(f'{k}=' for k in defaults)}"
            )
        out[key] = value
    return out


def _smooth_path(rng: np.random.Generator, t_s: FloatArray, n_terms: int = 3) -> FloatArray:
    """Sum of slow sinusoids with seeded frequencies and phases, in [-1, 1], shape (F,)."""
    freqs = rng.uniform(0.03, 0.17, n_terms)
    phases = rng.uniform(0, 2 * np.pi, n_terms)
    amps = rng.uniform(0.5, 1.0, n_terms)
    x = np.sum(amps[:, None] * np.sin(2 * np.pi * freqs[:, None] * t_s[None, :] + phases[:, None]), axis=0)
    return np.asarray(x / amps.sum(), dtype=np.float64)


def wand_scene(arg: str, seed: int) -> Scene:
    opts = _options("wand", arg, {"frames": "7200", "rate": "120", "spacing": "0/120/500"})
    try:
        n = int(opts["frames"])
        rate = float(opts["rate"])
        spacing = np.array([float(v) for v in opts["spacing"].split("/")])
    except ValueError as err:
        raise ConfigError(f"scene wand: bad option value in {arg!r} ({err})") from err
    if n < 1 or rate <= 0 or spacing.size < 3:
        raise ConfigError(f"scene wand: need frames ≥ 1, rate > 0 and ≥ 3 spacing values, got {arg!r}")
    rng = np.random.default_rng(seed)
    t = np.arange(n) / rate
    # Normalised sums of sinusoids rarely reach ±1, so stretch them and clip to the volume.
    centre = np.stack(
        [
            1700.0 * _smooth_path(rng, t, 4),
            1700.0 * _smooth_path(rng, t, 4),
            1000.0 + 1100.0 * _smooth_path(rng, t, 4),
        ],
        axis=1,
    )
    centre = np.clip(centre, [-900.0, -900.0, 300.0], [900.0, 900.0, 1600.0])
    azimuth = 2 * np.pi * 0.11 * t + rng.uniform(0, 2 * np.pi)
    elevation = 1.2 * _smooth_path(rng, t)  # about ±70°
    direction = np.stack(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)], axis=1
    )
    offsets = spacing - spacing.mean()
    positions = centre[:, None, :] + offsets[None, :, None] * direction[:, None, :]
    labels = tuple(f"wand_{v:g}" for v in spacing)
    return Scene(
        name="wand",
        rate_hz=rate,
        positions_mm=positions,
        labels=labels,
        marker_diameter_mm=16.0,
        up_axis="z",
        meta={"wand_spacing_mm": spacing.tolist(), "seed": seed},
    )


def lframe_scene(arg: str, seed: int) -> Scene:
    opts = _options(
        "lframe",
        arg,
        {"frames": "120", "rate": "120", "long": "600", "short": "400", "mid": "200", "height": "8"},
    )
    try:
        n, rate = int(opts["frames"]), float(opts["rate"])
        long_mm, short_mm, mid_mm, h = (float(opts[k]) for k in ("long", "short", "mid", "height"))
    except ValueError as err:
        raise ConfigError(f"scene lframe: bad option value in {arg!r} ({err})") from err
    pts = [[0.0, 0.0, h], [long_mm, 0.0, h], [0.0, short_mm, h]]
    labels = ["corner", "long", "short"]
    if mid_mm > 0:
        pts.append([mid_mm, 0.0, h])
        labels.append("mid")
    positions = np.repeat(np.asarray(pts)[None], max(1, n), axis=0)
    return Scene(
        name="lframe",
        rate_hz=rate,
        positions_mm=positions,
        labels=tuple(labels),
        marker_diameter_mm=16.0,
        up_axis="z",
        meta={"long_mm": long_mm, "short_mm": short_mm, "mid_mm": mid_mm, "height_mm": h, "seed": seed},
    )


register_scene("wand", wand_scene)
register_scene("lframe", lframe_scene)
