"""Rig files: mvcap's versioned JSON camera format, and importers for other tools' formats.

Owns `load_rig`, `save_rig`, `rig_to_dict`, `rig_from_dict` and `import_multiview_calibration` (the
`calibration.json` of `../shared/data/multiview/*`, metres → mm, axes kept). The format is documented in
README.md ("Rig file"); other tools read it, so change it only with a new `schema_version`.
"""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any, cast

import numpy as np

from mvcap.errors import DataFileError, GeometryError
from mvcap.geometry import Camera, Rig, UpAxis

RIG_FORMAT = "mvcap-rig"
RIG_SCHEMA_VERSION = 1


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    return {
        "format": RIG_FORMAT,
        "schema_version": RIG_SCHEMA_VERSION,
        "name": rig.name,
        "units": rig.units,
        "up_axis": rig.up_axis,
        "cameras": [
            {
                "name": c.name,
                "id": c.id,
                "image_size": list(c.image_size),
                "K": c.K.tolist(),
                "dist": c.dist.tolist(),
                "R": c.R.tolist(),
                "t": c.t_mm.tolist(),
            }
            for c in rig.cameras
        ],
        "pairs": [[rig.cameras[a].name, rig.cameras[b].name] for a, b in rig.pairs],
        "meta": rig.meta,
    }


def _require(obj: dict[str, Any], key: str, where: str) -> Any:
    if key not in obj:
        raise GeometryError(f"{where}: missing field {key!r}")
    return obj[key]


def rig_from_dict(data: dict[str, Any], source: str = "rig") -> Rig:
    """Build a rig from the JSON structure; errors name the camera and the field."""
    if data.get("format", RIG_FORMAT) != RIG_FORMAT:
        raise GeometryError(f"{source}: format is {data.get('format')!r}, expected {RIG_FORMAT!r}")
    version = data.get("schema_version", RIG_SCHEMA_VERSION)
    if version != RIG_SCHEMA_VERSION:
        raise GeometryError(f"{source}: schema_version {version} is not supported (this mvcap reads 1)")
    if data.get("units", "mm") != "mm":
        raise GeometryError(f"{source}: units must be 'mm', got {data.get('units')!r}")
    up = data.get("up_axis", "z")
    if up not in ("x", "y", "z"):
        raise GeometryError(f"{source}: up_axis must be x, y or z, got {up!r}")
    cams_raw = _require(data, "cameras", source)
    if not isinstance(cams_raw, list) or not cams_raw:
        raise GeometryError(f"{source}: 'cameras' must be a non-empty list")
    cameras = []
    for i, c in enumerate(cams_raw):
        where = f"{source}: cameras[{i}]"
        if not isinstance(c, dict):
            raise GeometryError(f"{where}: must be an object with name, image_size, K, R, t, got {c!r:.40}")
        name = str(_require(c, "name", where))
        where = f"{source}: camera {name!r}"
        size = _require(c, "image_size", where)
        try:
            cameras.append(
                Camera(
                    name=name,
                    id=int(c.get("id", i)),
                    image_size=(int(size[0]), int(size[1])),
                    K=np.asarray(_require(c, "K", where), dtype=np.float64),
                    dist=np.asarray(c.get("dist", []), dtype=np.float64),
                    R=np.asarray(_require(c, "R", where), dtype=np.float64),
                    t_mm=np.asarray(_require(c, "t", where), dtype=np.float64),
                )
            )
        except (TypeError, ValueError, IndexError) as err:
            if isinstance(err, GeometryError):
                raise
            raise GeometryError(f"{where}: {err}") from err
    rig = Rig(tuple(cameras), name=str(data.get("name", "rig")), up_axis=cast(UpAxis, up))
    pairs_raw = data.get("pairs") or []
    if not isinstance(pairs_raw, list) or not all(isinstance(p, list) and len(p) == 2 for p in pairs_raw):
        raise GeometryError(f"{source}: 'pairs' must be a list of [camera, camera] name pairs")
    pairs = tuple((rig.index(str(a)), rig.index(str(b))) for a, b in pairs_raw)
    meta = data.get("meta") or {}
    return Rig(rig.cameras, pairs, rig.name, "mm", rig.up_axis, dict(meta))


def load_rig(path: str | Path) -> Rig:
    """Read a rig file (mvcap JSON) or, recognised by its content, a multiview `calibration.json`."""
    p = Path(path)
    try:
        data = json.loads(p.read_text())
    except FileNotFoundError as err:
        raise DataFileError(p, "no such rig file") from err
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise DataFileError(p, f"not a readable JSON rig file ({err})") from err
    if not isinstance(data, dict):
        raise DataFileError(p, "a rig file must hold a JSON object")
    try:
        if (
            "format" not in data
            and "cameras" in data
            and data["cameras"]
            and "R_world_to_cam" in data["cameras"][0]
        ):
            return import_multiview_calibration(data, name=p.parent.name or p.stem)
        return rig_from_dict(data, source=str(p))
    except GeometryError as err:
        raise DataFileError(p, str(err).removeprefix(f"{p}: ")) from err


def save_rig(rig: Rig, path: str | Path) -> None:
    p = Path(path)
    tmp = p.with_suffix(p.suffix + ".tmp")
    try:
        tmp.write_text(json.dumps(rig_to_dict(rig), indent=1) + "\n")
        tmp.replace(p)
    except OSError as err:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise DataFileError(p, f"cannot write the rig file ({err.strerror or err})") from err


_UNIT_TO_MM = {"m": 1000.0, "cm": 10.0, "mm": 1.0}


def import_multiview_calibration(data: dict[str, Any], name: str = "multiview") -> Rig:
    """Import `../shared/data/multiview/*/calibration.json`: Xc = R (Xw − C), radial k1, k2; metres, Y up.

    Converted to mm; the file's axes are kept (so `up_axis` is taken from `world_up_axis`).
    """
    scale = _UNIT_TO_MM.get(str(data.get("units", "m")))
    if scale is None:
        raise GeometryError(f"{name}: unknown units {data.get('units')!r} (expected m, cm or mm)")
    up_text = str(data.get("world_up_axis", "+Z")).lower()
    up: UpAxis = "y" if "y" in up_text.split()[0] else ("x" if "x" in up_text.split()[0] else "z")
    cameras = []
    for i, c in enumerate(data["cameras"]):
        R = np.asarray(c["R_world_to_cam"], dtype=np.float64)
        C = np.asarray(c["camera_center_world"], dtype=np.float64) * scale
        K = np.array([[c["fx"], 0.0, c["cx"]], [0.0, c["fy"], c["cy"]], [0.0, 0.0, 1.0]])
        p1, p2 = (c.get("decentering") or [0.0, 0.0])[:2]
        dist = np.array([c.get("k1", 0.0), c.get("k2", 0.0), p1, p2, 0.0])
        w, h = c["image_size"]
        cameras.append(
            Camera(
                name=str(c.get("name", f"cam{i}")),
                id=int(c.get("index", i)),
                image_size=(int(w), int(h)),
                K=K,
                dist=dist,
                R=R,
                t_mm=-R @ C,
            )
        )
    return Rig(tuple(cameras), name=name, up_axis=up, meta={"imported_from": "multiview calibration.json"})
