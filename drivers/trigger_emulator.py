"""A software trigger box: the mvcap sync-box firmware (docs/trigger-protocol.md) emulated on a pseudo-terminal.

Responsible for: speaking the wire protocol from the box's side on the master end of an `os.openpty()` pair,
so that `drivers.trigger.SerialTriggerBox` (or any serial program) can open the slave tty like a real USB
serial port; pulse lines paced by the monotonic clock; fault injection for tests and demos (garbage bytes,
skipped sequence numbers, a box that stops answering, and an unplug that makes the port disappear).
NOT responsible for: triggering cameras (there is no hardware line), the host-side driver, or timing accuracy
beyond what a Python thread gives (pulses are scheduled on `time.monotonic_ns()` and may be sent late, but
always carry their scheduled timestamp, like a hardware timer would).

Usage::

    emu = TriggerEmulator(link_path=tmp / "ttyMVCAP")   # optional stable name, like a udev symlink
    port = emu.start()                                  # path to open with serial.serial_for_url(port)
    ...
    emu.unplug()                                        # the port vanishes; start a new emulator to "replug"
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import select
import threading
import time
import tty
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from drivers.base import TriggerPulse
    from drivers.trigger import SerialTriggerBox

log = logging.getLogger(__name__)

FIRMWARE_VERSION = "1.2.0"
PROTOCOL_VERSION = 1
MAX_RATE_HZ = 2000.0
MAX_LINE_BYTES = 64


class TriggerEmulator:
    """Fake sync-box firmware on a pty. Thread-safe controls; one firmware thread (`trigger-emu`)."""

    def __init__(
        self,
        link_path: str | Path | None = None,
        *,
        firmware_version: str = FIRMWARE_VERSION,
        garbage_every: int = 0,
    ) -> None:
        """`link_path`: also expose the slave tty under this symlink (replaced if present).

        `garbage_every`: if > 0, write a line of garbage after every that many pulses.
        """
        self.link_path = Path(link_path) if link_path is not None else None
        self.firmware_version = firmware_version
        self.garbage_every = int(garbage_every)
        self._master: int | None = None
        self._slave: int | None = None
        self._slave_name = ""
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._boot_ns = time.monotonic_ns()
        self._responding = True
        self._running = False
        self._rate_hz = 0.0
        self._seq = 0
        self._next_ns = 0
        self._pending_skip = 0
        self._pending_garbage: list[bytes] = []
        self.pulses_sent = 0
        self.commands_received = 0
        self.tx_dropped = 0

    # ---- lifecycle -------------------------------------------------------------------------------------

    def start(self) -> str:
        """Create the pty, start the firmware thread, return the path the host should open."""
        if self._thread is not None:
            raise RuntimeError("TriggerEmulator already started")
        master, slave = os.openpty()
        tty.setraw(slave)  # no echo, no line editing: the host sees exactly what the firmware writes
        os.set_blocking(master, False)
        self._master, self._slave = master, slave
        self._slave_name = os.ttyname(slave)
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link_path.unlink()
            self.link_path.symlink_to(self._slave_name)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="trigger-emu", daemon=True)
        self._thread.start()
        return self.port

    @property
    def port(self) -> str:
        """The path to open: the symlink if one was asked for, else the slave tty (`/dev/pts/N`)."""
        return str(self.link_path) if self.link_path is not None else self._slave_name

    def stop(self) -> None:
        """Stop the firmware and close the pty (the host sees the port disappear). Idempotent."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._thread = None
        for fd in (self._master, self._slave):
            if fd is not None:
                with contextlib.suppress(OSError):
                    os.close(fd)
        self._master = self._slave = None
        if self.link_path is not None:
            with contextlib.suppress(FileNotFoundError):
                if self.link_path.is_symlink() and os.readlink(self.link_path) == self._slave_name:
                    self.link_path.unlink()

    def unplug(self) -> None:
        """Pull the USB cable: same as `stop()`; a new `TriggerEmulator(link_path=...)` plugs it back in."""
        self.stop()

    def __enter__(self) -> TriggerEmulator:
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # ---- fault injection -------------------------------------------------------------------------------

    def inject_garbage(self, data: bytes = b"\x00\xff#!garbage~~\n") -> None:
        """Write these raw bytes to the host as soon as possible (line noise, a baud-rate mismatch...)."""
        with self._lock:
            self._pending_garbage.append(bytes(data))

    def skip_sequence(self, n: int) -> None:
        """Jump the pulse sequence by `n` (as if `n` pulses were lost on the wire)."""
        with self._lock:
            self._pending_skip += int(n)

    def set_responding(self, responding: bool) -> None:
        """`False`: the firmware hangs: it reads and ignores commands and sends no pulses."""
        with self._lock:
            if responding and not self._responding:
                self._next_ns = max(self._next_ns, time.monotonic_ns())  # resume without a burst
            self._responding = bool(responding)

    @property
    def running(self) -> bool:
        with self._lock:
            return self._running

    @property
    def rate_hz(self) -> float:
        with self._lock:
            return self._rate_hz

    # ---- firmware --------------------------------------------------------------------------------------

    def _t_us(self, t_ns: int | None = None) -> int:
        return ((time.monotonic_ns() if t_ns is None else t_ns) - self._boot_ns) // 1000

    def _write(self, data: bytes) -> bool:
        """Write to the host; like a UART FIFO, drop (and count) what does not fit."""
        if self._master is None:
            return False
        try:
            os.write(self._master, data)
        except BlockingIOError:
            self.tx_dropped += 1
            return False
        except OSError as err:
            if err.errno != errno.EIO:  # EIO: nobody has the slave open; the bytes are lost, like a UART's
                log.debug("emulator write failed: %s", err)
            self.tx_dropped += 1
            return False
        return True

    def _run(self) -> None:
        buf = b""
        while not self._stop.is_set():
            timeout_s = self._wait_s()
            master = self._master
            if master is None:
                return
            try:
                ready, _, _ = select.select([master], [], [], timeout_s)
            except (OSError, ValueError):
                return
            if ready:
                buf = self._read_commands(buf)
            self._flush_garbage()
            self._emit_due_pulses()

    def _wait_s(self) -> float:
        with self._lock:
            if not (self._running and self._responding):
                return 0.05
            return max(0.0, min(0.05, (self._next_ns - time.monotonic_ns()) / 1e9))

    def _read_commands(self, buf: bytes) -> bytes:
        assert self._master is not None
        try:
            chunk = os.read(self._master, 4096)
        except BlockingIOError:
            return buf
        except OSError:  # EIO while the host has the port closed
            time.sleep(0.01)
            return buf
        buf += chunk
        while b"\n" in buf:
            line, buf = buf.split(b"\n", 1)
            self.commands_received += 1
            with self._lock:
                responding = self._responding
            if responding:
                reply = self._handle(line.strip().decode("ascii", errors="replace"))
                self._write(reply.encode("ascii") + b"\n")
        if len(buf) > MAX_LINE_BYTES:
            buf = b""
            self._write(b"ERR 4 line too long\n")
        return buf

    def _handle(self, cmd: str) -> str:
        """One command line → one reply line (docs/trigger-protocol.md §Commands)."""
        word, _, arg = cmd.partition(" ")
        word = word.upper()
        if word == "VERSION?":
            return f"OK VERSION mvcap-syncbox {self.firmware_version} proto {PROTOCOL_VERSION}"
        if word == "STATUS?":
            return self._status_line()
        if word == "PING":
            return "OK PONG"
        if word == "STOP":
            with self._lock:
                self._running = False
            return "OK STOP"
        if word == "START":
            return self._start(arg.strip())
        return f"ERR 1 unknown command {word[:16]!r}"

    def _start(self, arg: str) -> str:
        try:
            rate_hz = float(arg)
        except ValueError:
            return "ERR 2 START needs a rate in Hz, e.g. START 240"
        if not 0.0 < rate_hz <= MAX_RATE_HZ:
            return f"ERR 3 rate {rate_hz:g} Hz out of range (0, {MAX_RATE_HZ:g}]"
        with self._lock:
            self._rate_hz = rate_hz
            self._running = True
            self._seq = 0
            self._next_ns = time.monotonic_ns()
        return f"OK START {rate_hz:g}"

    def _status_line(self) -> str:
        with self._lock:
            running, rate_hz, seq = self._running, self._rate_hz, self._seq
        return (
            f"OK STATUS running={int(running)} rate_hz={rate_hz:g} seq={seq} "
            f"t_us={self._t_us()} tx_dropped={self.tx_dropped}"
        )

    def _flush_garbage(self) -> None:
        with self._lock:
            pending, self._pending_garbage = self._pending_garbage, []
        for data in pending:
            self._write(data)

    def _emit_due_pulses(self) -> None:
        """Send every pulse whose scheduled time has come, stamped with that scheduled time."""
        now_ns = time.monotonic_ns()
        while True:
            with self._lock:
                if not (self._running and self._responding) or self._next_ns > now_ns:
                    return
                self._seq += self._pending_skip
                self._pending_skip = 0
                seq, t_ns = self._seq, self._next_ns
                self._seq += 1
                self._next_ns += round(1e9 / self._rate_hz)
            self._write(f"T {seq} {self._t_us(t_ns)}\n".encode("ascii"))
            self.pulses_sent += 1
            if self.garbage_every > 0 and self.pulses_sent % self.garbage_every == 0:
                self._write(b"\x07~#garbage\xfe\n")


class EmulatedTriggerBox:
    """The `emulator://` trigger backend: a `TriggerEmulator` on a pty and a `SerialTriggerBox` reading it.

    For demos and the live page without a sync box. Its pulses reach no camera, so `status()` always says
    `synchronised: False` and why, whatever the firmware reports.
    """

    def __init__(self, emulator: TriggerEmulator, box: SerialTriggerBox) -> None:
        self._emulator = emulator
        self._box = box

    def start(self, rate_hz: float) -> None:
        self._box.start(rate_hz)

    def stop(self) -> None:
        self._box.stop()

    def read_pulse(self, timeout_s: float = 1.0) -> TriggerPulse | None:
        return self._box.read_pulse(timeout_s)

    def status(self) -> dict[str, Any]:
        st = dict(self._box.status())
        st.update(
            synchronised=False,
            reason="software trigger emulator: its pulses reach no camera; not hardware-synchronised",
        )
        return st

    def close(self) -> None:
        try:
            self._box.close()
        finally:
            self._emulator.stop()


def open_emulated(url: str, options: dict[str, Any]) -> EmulatedTriggerBox:
    """Opener of `drivers.registry` for `emulator://`: starts the emulator, opens a serial box on its pty."""
    from drivers.trigger import open_serial

    emulator = TriggerEmulator()
    port = emulator.start()
    try:
        box = open_serial(port, options)
    except BaseException:
        emulator.stop()
        raise
    return EmulatedTriggerBox(emulator, box)
