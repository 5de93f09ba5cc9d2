"""`mvcap list-devices`: every camera and trigger box mvcap could open here, with the URL to put in the config.

Lists V4L2 nodes (stable names from the udev rule and /dev/v4l/by-id first), Aravis GenICam cameras, serial
ports (for the trigger box) and the mock cameras of the built-in rig presets. A backend that cannot be used on
this machine is listed with the reason and what to install. NOT here: opening or configuring devices.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from typing import Any

NAME = "list-devices"
HELP = "list cameras (V4L2, Aravis, mock) and serial ports for the trigger box, with their URLs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--fake", action="store_true", help="also enable Aravis's in-process fake camera (Fake_1)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _section(probe: Callable[[], list[dict[str, Any]]]) -> dict[str, Any]:
    """Run one backend's probe; a failure becomes the section's reason, never an exception."""
    from mvcap.errors import MvcapError

    try:
        return {"available": True, "reason": "", "devices": probe()}
    except (MvcapError, ImportError, OSError) as err:
        return {"available": False, "reason": str(err), "devices": []}


def _v4l2() -> list[dict[str, Any]]:
    import cv2

    from drivers.v4l2 import list_v4l2_devices

    if not cv2.videoio_registry.hasBackend(cv2.CAP_V4L2):
        raise OSError("this OpenCV build has no V4L2 backend; install opencv-python-headless from PyPI")
    return list_v4l2_devices()


def _mock() -> list[dict[str, Any]]:
    from mvcap.presets import PRESETS, make_preset

    out = []
    for preset in PRESETS:
        rig = make_preset(preset)
        for i, cam in enumerate(rig.cameras):
            out.append({"url": f"mock://{preset}/{i}", "name": f"{preset} camera {cam.name}"})
    return out


def collect(fake: bool) -> dict[str, dict[str, Any]]:
    from drivers.aravis import list_aravis_devices
    from drivers.trigger import list_serial_ports

    sections = {
        "v4l2": _section(_v4l2),
        "aravis": _section(lambda: list_aravis_devices(enable_fake=fake)),
        "serial": _section(list_serial_ports),
        "mock": _section(_mock),
    }
    if sections["v4l2"]["available"] and not sections["v4l2"]["devices"]:
        sections["v4l2"]["reason"] = "no /dev/video* nodes (no camera plugged in, or the kernel has no V4L2)"
    return sections


_TITLES = {
    "v4l2": "V4L2 cameras",
    "aravis": "Aravis (GenICam) cameras",
    "serial": "Serial ports (trigger box)",
    "mock": "Mock cameras",
}


def _describe(kind: str, d: dict[str, Any]) -> str:
    if kind == "v4l2":
        return f"{d['url']}" + (f"  -> {d['target']}" if d["kind"] == "link" else "")
    if kind == "aravis":
        return f"{d['url']}  {d['vendor']} {d['model']} serial {d['serial']} ({d['protocol']} {d['address']})"
    if kind == "serial":
        return f"{d['url']}  {d['description']}"
    return f"{d['url']}  {d['name']}"


def run(args: argparse.Namespace) -> int:
    sections = collect(bool(args.fake))
    if args.json:
        print(json.dumps(sections, indent=2))  # noqa: T201 - the command's output
        return 0
    lines = []
    for kind, sec in sections.items():
        lines.append(f"{_TITLES[kind]}:")
        if not sec["available"]:
            lines.append(f"  unavailable: {sec['reason']}")
        elif not sec["devices"]:
            lines.append(f"  none found{': ' + sec['reason'] if sec['reason'] else ''}")
        lines += [f"  {_describe(kind, d)}" for d in sec["devices"]]
    print("\n".join(lines))  # noqa: T201 - the command's output
    return 0
