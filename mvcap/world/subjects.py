"""Test subjects of other body proportions: a labelled take replayed rescaled and from a later frame (issue 14).

Owns the `subject:PATH?scale=S&start=F` scene: the C3D or TRC take at PATH (`mvcap.world.files`) with every
marker moved to root + S·(p − root) in each frame, where the root is the frame's marker centroid brought down to
the take's floor (the 1st percentile of the up coordinate), so that the subject stands on the same floor S times
taller and wider and every rigid segment stays rigid with its distances scaled by S; and starting at the take's
frame F (frame 0 of the scene is frame F of the file). `scale` 0.5–2 (default 1), `start` ≥ 0 (default 0). The
scene's name starts with the source's `c3d:`/`trc:` spec, so that presets are placed around its motion.
NOT here: reading the files (`mvcap.world.files`), labelling (`fusion.labeling`).
"""

from __future__ import annotations

import warnings
from urllib.parse import parse_qs

import numpy as np

from mvcap.errors import ConfigError
from mvcap.world import FloatArray, Scene, register_scene
from mvcap.world.files import read_c3d, read_trc
from mvcap.world.visibility import estimate_body

_AXES = {"x": 0, "y": 1, "z": 2}


def rescale_subject(positions_mm: FloatArray, scale: float, up_axis: str) -> FloatArray:
    """Positions (F, M, 3) scaled by `scale` about each frame's centroid on the take's floor; NaN kept."""
    up = _AXES.get(up_axis, 2)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # frames with every marker missing
        root = np.nanmean(positions_mm, axis=1, keepdims=True)  # (F, 1, 3)
    root[..., up] = np.nanpercentile(positions_mm[..., up], 1.0)
    return np.asarray(root + scale * (positions_mm - root), dtype=np.float64)


def _options(query: str) -> tuple[float, int]:
    try:
        opts = {k: v[-1] for k, v in parse_qs(query, strict_parsing=bool(query)).items()}
    except ValueError as err:
        raise ConfigError(f"subject scene options {query!r}: expected scale=S&start=F") from err
    unknown = set(opts) - {"scale", "start"}
    if unknown:
        raise ConfigError(f"subject scene: unknown option(s) {', '.join(sorted(unknown))}; use scale, start")
    try:
        scale, start = float(opts.get("scale", "1")), int(opts.get("start", "0"))
    except ValueError as err:
        raise ConfigError(
            f"subject scene options {query!r}: scale must be a number, start an integer"
        ) from err
    if not 0.5 <= scale <= 2.0 or start < 0:
        raise ConfigError(f"subject scene: scale {scale} must be within 0.5–2 and start {start} not negative")
    return scale, start


def subject_scene(arg: str, seed: int = 0) -> Scene:
    """`subject:PATH?scale=S&start=F` (see the module docstring)."""
    path, _, query = arg.partition("?")
    scale, start = _options(query)
    source = read_trc(path) if path.lower().endswith(".trc") else read_c3d(path)
    if start >= source.n_frames:
        raise ConfigError(f"subject scene: start {start} is past the take's {source.n_frames} frames")
    xyz = rescale_subject(source.positions_mm, scale, source.up_axis)[start:]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        axis, radius, normals = estimate_body(xyz, source.up_axis)
    return Scene(
        name=f"{source.name}?scale={scale:g}&start={start}",
        rate_hz=source.rate_hz,
        positions_mm=xyz,
        labels=source.labels,
        marker_diameter_mm=source.marker_diameter_mm,
        up_axis=source.up_axis,
        normals=normals,
        body_axis_mm=axis,
        body_radius_mm=radius,
        meta={**source.meta, "scale": scale, "start": start},
    )


register_scene("subject", subject_scene)
