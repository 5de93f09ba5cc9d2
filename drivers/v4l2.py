"""The raw V4L2 layer under the OpenCV camera: named controls through ioctl, and the device nodes.

Responsible for: setting a control by the name `v4l2-ctl` prints (`set_v4l2_control`, VIDIOC_QUERYCTRL +
VIDIOC_S_CTRL), which is how vendor controls OpenCV has no CAP_PROP for (external trigger) are reached; listing
V4L2 nodes with their stable names (`list_v4l2_devices`).
NOT responsible for: opening or grabbing (`drivers.opencv`), threads, reconnection.

Untested here: a live V4L2 device (this machine's kernel has no V4L2, see platform notes §3). The control ioctl's
failure path is tested; the ioctl layout follows linux/videodev2.h.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import re
import struct
from collections.abc import Iterator
from pathlib import Path

from mvcap.errors import DeviceNotFoundError, DriverError

log = logging.getLogger(__name__)

# V4L2 controls (linux/videodev2.h), for vendor controls OpenCV has no CAP_PROP for

_QUERYCTRL_FMT = "=II32siiiiI2I"  # struct v4l2_queryctrl: id, type, name[32], min, max, step, default, flags
_CONTROL_FMT = "=Ii"  # struct v4l2_control: id, value


def _iowr(nr: int, size: int) -> int:
    return (3 << 30) | (size << 16) | (ord("V") << 8) | nr  # _IOWR('V', nr, size) on x86 and ARM


VIDIOC_QUERYCTRL = _iowr(36, struct.calcsize(_QUERYCTRL_FMT))
VIDIOC_S_CTRL = _iowr(28, struct.calcsize(_CONTROL_FMT))
_CTRL_FLAG_NEXT_CTRL = 0x80000000
_CTRL_FLAG_DISABLED = 0x0001


def control_var_name(name: str) -> str:
    """A control's name as `v4l2-ctl` prints it: "Exposure, Auto" → "exposure_auto"."""
    return re.sub(r"[^a-z0-9]+", "_", name.lower()).strip("_")


def _iter_controls(fd: int) -> Iterator[tuple[int, str]]:
    query_id = _CTRL_FLAG_NEXT_CTRL
    while True:
        buf = bytearray(struct.pack(_QUERYCTRL_FMT, query_id, 0, b"", 0, 0, 0, 0, 0, 0, 0))
        try:
            fcntl.ioctl(fd, VIDIOC_QUERYCTRL, buf)
        except OSError as err:
            if err.errno == errno.EINVAL:  # past the last control
                return
            raise
        cid, _type, raw_name, *_, flags, _r0, _r1 = struct.unpack(_QUERYCTRL_FMT, bytes(buf))
        if not flags & _CTRL_FLAG_DISABLED:
            yield cid, control_var_name(raw_name.split(b"\0", 1)[0].decode("ascii", "replace"))
        query_id = cid | _CTRL_FLAG_NEXT_CTRL


def set_v4l2_control(path: str, name: str, value: int) -> None:
    """Set the V4L2 control called `name` (v4l2-ctl spelling) to `value` with VIDIOC_S_CTRL.

    This is how vendor controls such as `trigger_mode` (The Imaging Source, e-con, Arducam UVC extensions mapped
    by their drivers) are reached. Raises `DriverError` if the device is not V4L2 or lacks the control.
    """
    try:
        fd = os.open(path, os.O_RDWR | os.O_NONBLOCK)
    except OSError as err:
        raise DeviceNotFoundError(path, f"cannot open to set control {name!r} ({err})") from err
    try:
        controls = dict((n, cid) for cid, n in _iter_controls(fd))
        if name not in controls:
            raise DriverError(
                path,
                f"camera has no control {name!r} (it has: {', '.join(sorted(controls)) or 'none'}); set "
                "trigger_control to the name `v4l2-ctl -d DEVICE --list-ctrls` shows, or trigger_mode = false",
            )
        fcntl.ioctl(fd, VIDIOC_S_CTRL, bytearray(struct.pack(_CONTROL_FMT, controls[name], value)))
    except OSError as err:
        problem = (
            "is not a V4L2 device" if err.errno == errno.ENOTTY else f"refused control {name}={value} ({err})"
        )
        raise DriverError(path, problem) from err
    finally:
        os.close(fd)


def list_v4l2_devices(dev: Path = Path("/dev")) -> list[dict[str, str]]:
    """V4L2 nodes: stable names first (`/dev/mvcap/*`, `/dev/v4l/by-id/*`, each with its target), then /dev/video*."""
    out: list[dict[str, str]] = []
    seen: set[str] = set()
    for pattern in ("mvcap/cam-*", "v4l/by-id/*", "video*"):
        for path in sorted(dev.glob(pattern)):
            target = str(path.resolve())
            kind = "node" if str(path) == target else "link"
            if kind == "node" and target in seen:
                continue
            seen.add(target)
            out.append({"path": str(path), "url": f"v4l2://{path}", "target": target, "kind": kind})
    return out
