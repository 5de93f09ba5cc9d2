"""`mvcap list-devices`: every camera and trigger box mvcap could open here, with the URL to put in the config.

Lists V4L2 nodes (stable names from the udev rule and /dev/v4l/by-id first), Aravis GenICam cameras, serial
ports (for the trigger box) and the mock cameras of the built-in rig presets. A backend that cannot be used on
this machine is listed with the reason and what to install. NOT here: finding them (`drivers.registry`).
"""

from __future__ import annotations

import argparse
import json

NAME = "list-devices"
HELP = "list cameras (V4L2, Aravis, mock) and serial ports for the trigger box, with their URLs"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--fake", action="store_true", help="also enable Aravis's in-process fake camera (Fake_1)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _describe(kind: str, d: dict[str, str]) -> str:
    if kind == "v4l2":
        return f"{d['url']}" + (f"  -> {d['target']}" if d["kind"] == "link" else "")
    if kind == "aravis":
        return f"{d['url']}  {d['vendor']} {d['model']} serial {d['serial']} ({d['protocol']} {d['address']})"
    if kind == "serial":
        return f"{d['url']}  {d['description']}"
    return f"{d['url']}  {d['name']}"


def run(args: argparse.Namespace) -> int:
    from drivers.registry import list_devices

    sections = list_devices(enable_fake=bool(args.fake))
    if args.json:
        out = {
            kind: {"available": sec.available, "reason": sec.reason, "devices": sec.devices}
            for kind, sec in sections.items()
        }
        print(json.dumps(out, indent=2))  # noqa: T201 - the command's output
        return 0
    lines = []
    for kind, sec in sections.items():
        lines.append(f"{sec.title}:")
        if not sec.available:
            lines.append(f"  unavailable: {sec.reason}")
        elif not sec.devices:
            lines.append(f"  none found{': ' + sec.reason if sec.reason else ''}")
        lines += [f"  {_describe(kind, d)}" for d in sec.devices]
    print("\n".join(lines))  # noqa: T201 - the command's output
    return 0
