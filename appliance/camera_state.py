"""Camera settings kept across restarts: what the page or `PATCH /cameras/{id}?persist=true` asked to keep.

Owns the state folder's `camera-settings.json` (per camera index and URL: exposure, gain, ... as the camera took
them) and reading it back over the config's `[[cameras]] settings` at start. A saved entry applies only to a
camera whose URL is the same as when it was saved, so moving cameras around in the config never hands one
camera's settings to another. NOT here: checking or applying settings (`appliance.capture_service`).
"""

from __future__ import annotations

import json
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from mvcap.errors import ConfigError

SETTINGS_FILE = "camera-settings.json"
_LOCK = threading.Lock()


def load_saved_settings(path: Path, urls: Sequence[str]) -> list[dict[str, Any]]:
    """Per camera index (of `urls`), the settings saved for that camera at that URL ({} when none)."""
    out: list[dict[str, Any]] = [{} for _ in urls]
    if not path.exists():
        return out
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        for cam in doc["cameras"]:
            i = int(cam["camera"])
            if 0 <= i < len(urls) and cam["url"] == urls[i]:
                out[i] = {str(k): v for k, v in dict(cam["settings"]).items()}
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise ConfigError(
            f"{path}: not a camera settings file mvcap wrote ({err}); delete it or fix it"
        ) from err
    return out


def save_settings(path: Path, camera: int, url: str, settings: Mapping[str, Any]) -> None:
    """Merge `settings` into camera `camera`'s saved entry (atomic rewrite)."""
    with _LOCK:
        doc: dict[str, Any] = {"format": "mvcap-camera-settings", "cameras": []}
        if path.exists():
            try:
                doc = json.loads(path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as err:
                raise ConfigError(f"{path}: cannot read it ({err}); delete it") from err
        cams = [c for c in doc.get("cameras", []) if not (c.get("camera") == camera and c.get("url") == url)]
        old = next(
            (c for c in doc.get("cameras", []) if c.get("camera") == camera and c.get("url") == url), None
        )
        merged = {**(old["settings"] if old else {}), **dict(settings)}
        cams.append({"camera": camera, "url": url, "settings": merged})
        doc["cameras"] = sorted(cams, key=lambda c: int(c["camera"]))
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(doc, indent=1), encoding="utf-8")
            tmp.replace(path)
        except OSError as err:
            raise ConfigError(f"{path}: cannot save camera settings ({err.strerror or err})") from err
