"""systemd's notify protocol (`Type=notify`, `WatchdogSec=`) in stdlib: READY=1, WATCHDOG=1, STATUS=, STOPPING=1.

Owns sending one datagram to `$NOTIFY_SOCKET` (a path, or `@name` for an abstract socket) and reading the
watchdog interval from `$WATCHDOG_USEC`. Without `$NOTIFY_SOCKET` (not under systemd) every call is a no-op.
NOT here: deciding when the appliance is ready or healthy (`appliance.compose`, `appliance.pipeline`).
"""

from __future__ import annotations

import logging
import os
import socket

log = logging.getLogger(__name__)


def notify(state: str) -> bool:
    """Send `state` (e.g. "READY=1") to systemd; False if not under systemd or the send failed."""
    addr = os.environ.get("NOTIFY_SOCKET")
    if not addr:
        return False
    if addr.startswith("@"):
        addr = "\0" + addr[1:]  # abstract namespace socket
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC) as sock:
            # Never block the caller (the pipeline thread pings the watchdog): a full queue drops the message.
            sock.sendto(state.encode(), socket.MSG_DONTWAIT, addr)
    except BlockingIOError:
        return False
    except OSError as err:
        log.warning("cannot notify systemd at %s: %s", os.environ.get("NOTIFY_SOCKET"), err)
        return False
    return True


def watchdog_interval_s() -> float | None:
    """How often to send WATCHDOG=1 (half of `WatchdogSec`), or None when no watchdog is configured for us."""
    usec = os.environ.get("WATCHDOG_USEC")
    pid = os.environ.get("WATCHDOG_PID")
    if not usec or (pid and pid.isdigit() and int(pid) != os.getpid()):
        return None
    try:
        return max(int(usec) / 2e6, 0.01)
    except ValueError:
        return None
