"""The trigger box: the host side of the mvcap sync-box wire protocol (docs/trigger-protocol.md), and free-run.

Responsible for: opening the box with `serial.serial_for_url` (`open_serial`, the opener `drivers.registry`
calls for serial URLs: real ports, `/dev/mvcap/trigger`, `loop://`, ptys); one reader thread per box
(`trigger:<port>`) that owns all reads, parses pulse lines into a bounded queue (oldest dropped and counted)
and replies into a reply queue; commands (`START`, `STOP`, `STATUS?`, `VERSION?`) written under a lock by the
caller and answered through that queue; resynchronisation (garbage lines counted, sequence gaps and restarts
reported, pulses whose time goes backwards dropped and counted); reconnecting with exponential backoff when the
port disappears, and restarting the pulse train if it was running. `status()` reports all of it and never raises.
`FreeRunTrigger` (`open_free_run`) stands in when there is no box: it ticks on the host's monotonic clock and its
status says `synchronised: False` — the capture code (`appliance.capture`) shows that to the operator as
"not hardware-synchronised".
NOT responsible for: assigning pulses to camera frames or building frame sets (`appliance.capture`), the box's
firmware (see `drivers.trigger_emulator` for a software one), or modem-line handshakes.

`status()` keys (stable; the web UI and `appliance.capture` read them): kind, url, connected, synchronised,
reason, running, rate_hz, firmware, pulses, last_seq, last_pulse_age_s, missed_pulses, seq_gaps, last_gap,
seq_restarts, time_backwards, dropped_pulses, garbage_lines, box_errors, reconnects, disconnects, last_error.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from typing import Any

from drivers.base import TriggerPulse
from drivers.config import FreeRunTriggerConfig, TriggerBoxConfig, validate_options
from mvcap.errors import DeviceNotFoundError, DeviceTimeoutError, DriverError

log = logging.getLogger(__name__)

MAX_LINE_BYTES = 128
PortOpener = Callable[[], Any]
"""() -> an open pyserial port (anything with read/write/close/in_waiting)."""


def open_serial(url: str, options: dict[str, Any]) -> SerialTriggerBox:
    """Opener of `drivers.registry` for a box at a serial URL: `TriggerBoxConfig` options."""
    return SerialTriggerBox.create(validate_options(TriggerBoxConfig, url, {**options, "url": url}))


def open_free_run(url: str | None, options: dict[str, Any]) -> FreeRunTrigger:
    """Opener of `drivers.registry` for no box (`url` None, "", "none" or "free-run"): `FreeRunTriggerConfig`."""
    opts = {k: v for k, v in options.items() if k != "url"}
    return FreeRunTrigger(validate_options(FreeRunTriggerConfig, "free-run trigger", opts))


def _serial_opener(config: TriggerBoxConfig) -> PortOpener:
    def open_port() -> Any:
        import serial

        return serial.serial_for_url(
            config.url, baudrate=config.baudrate, timeout=0.05, write_timeout=1.0, exclusive=config.exclusive
        )

    return open_port


class SerialTriggerBox:
    """A sync box on a serial port. `create()` opens it; `__init__` takes an already open port (for tests)."""

    def __init__(self, port: Any, config: TriggerBoxConfig, opener: PortOpener | None = None) -> None:
        self.config = config
        self.url = config.url
        self._log = log.getChild(config.url.rsplit("/", 1)[-1] or "port")
        self._opener = opener
        self._port: Any | None = port
        self._write_lock = threading.Lock()
        self._cmd_lock = threading.Lock()
        self._replies: queue.Queue[str] = queue.Queue(maxsize=16)
        self._pulses: deque[TriggerPulse] = deque(maxlen=config.queue_size)
        self._pulse_ready = threading.Condition()
        self._stop = threading.Event()
        self._want_running = False
        self._rate_hz = config.rate_hz
        self._buf = b""
        self._stats: dict[str, Any] = {
            "running": False,
            "firmware": "",
            "pulses": 0,
            "last_seq": None,
            "missed_pulses": 0,
            "seq_gaps": 0,
            "last_gap": None,
            "seq_restarts": 0,
            "time_backwards": 0,
            "dropped_pulses": 0,
            "garbage_lines": 0,
            "box_errors": 0,
            "reconnects": 0,
            "disconnects": 0,
            "last_error": "",
        }
        self._last_t_us = -1
        self._last_pulse_ns = 0
        self._thread = threading.Thread(target=self._run, name=f"trigger:{self.url}", daemon=True)
        self._thread.start()

    @classmethod
    def create(cls, config: TriggerBoxConfig) -> SerialTriggerBox:
        """Open the port, check the box answers `VERSION?`; close everything again if it does not."""
        import serial

        opener = _serial_opener(config)
        try:
            port = opener()
        except (serial.SerialException, OSError, ValueError) as err:
            raise DeviceNotFoundError(
                config.url,
                f"cannot open the trigger box port ({err}); check the cable and the udev rule, "
                "or run `mvcap list-devices` to see the serial ports",
            ) from err
        box = cls(port, config, opener)
        try:
            box.version()
        except DriverError:
            box.close()
            raise
        return box

    # ---- commands ----------------------------------------------------------------------------------------

    def version(self) -> str:
        """Ask `VERSION?`; returns e.g. "mvcap-syncbox 1.2.0 proto 1"."""
        reply = self._command("VERSION?")
        return reply.removeprefix("OK VERSION").strip()

    def start(self, rate_hz: float) -> None:
        """Start the pulse train at `rate_hz`; the box restarts its sequence at 0."""
        if not 0.0 < rate_hz <= 2000.0:
            raise DriverError(
                self.url, f"trigger rate {rate_hz} Hz is out of range (0, 2000]; change rate_hz"
            )
        self._rate_hz = float(rate_hz)
        self._want_running = True
        self._stats["last_seq"] = None  # the box restarts at 0: not a restart to report
        self._last_t_us = -1
        self._command(f"START {rate_hz:g}")

    def stop(self) -> None:
        self._want_running = False
        self._command("STOP")

    def box_status(self) -> dict[str, str]:
        """The box's own `STATUS?` fields as strings (running, rate_hz, seq, t_us, tx_dropped)."""
        reply = self._command("STATUS?")
        return dict(f.split("=", 1) for f in reply.split()[2:] if "=" in f)

    def _command(self, line: str) -> str:
        timeout_s = self.config.command_timeout_s
        with self._cmd_lock:
            while not self._replies.empty():
                self._replies.get_nowait()
            self._write(line)
            try:
                reply = self._replies.get(timeout=timeout_s)
            except queue.Empty:
                raise DeviceTimeoutError(
                    self.url,
                    f"trigger box did not answer {line!r} within {timeout_s:g} s; check it is powered, "
                    "runs mvcap-syncbox firmware and the port URL is right",
                ) from None
        if reply.startswith("ERR"):
            self._stats["box_errors"] += 1
            raise DriverError(self.url, f"trigger box rejected {line!r}: {reply}")
        return reply

    def _write(self, line: str) -> None:
        with self._write_lock:
            port = self._port
            if port is None:
                raise DriverError(
                    self.url,
                    f"trigger box is disconnected ({self._stats['last_error']}); mvcap keeps reconnecting, "
                    "check the USB cable",
                )
            try:
                port.write(line.encode("ascii") + b"\n")
            except Exception as err:  # serial.SerialException, OSError, write timeout
                raise DriverError(
                    self.url, f"cannot write to the trigger box ({err}); check the cable"
                ) from err

    # ---- pulses ------------------------------------------------------------------------------------------

    def read_pulse(self, timeout_s: float = 1.0) -> TriggerPulse | None:
        """The oldest queued pulse, or None if none arrives within `timeout_s`."""
        with self._pulse_ready:
            if not self._pulses:
                self._pulse_ready.wait(timeout=timeout_s)
            return self._pulses.popleft() if self._pulses else None

    def status(self) -> dict[str, Any]:
        connected = self._port is not None
        running = bool(self._stats["running"]) and self._want_running
        age_s = (time.monotonic_ns() - self._last_pulse_ns) / 1e9 if self._last_pulse_ns else None
        fresh = age_s is not None and age_s <= self.config.stale_after_s
        if not connected:
            reason = f"trigger box disconnected ({self._stats['last_error']}); reconnecting"
        elif not running:
            reason = "trigger box connected but not started"
        elif not fresh:
            reason = "trigger box running but no pulse received recently; is it responding?"
        else:
            reason = ""
        return {
            **self._stats,
            "kind": "serial",
            "url": self.url,
            "connected": connected,
            "synchronised": connected and running and fresh,
            "reason": reason,
            "running": running,
            "rate_hz": self._rate_hz,
            "last_pulse_age_s": age_s,
        }

    def close(self) -> None:
        """Stop the pulses if possible, stop the reader thread, close the port. Idempotent, never raises."""
        if self._stop.is_set():
            return
        if self._want_running and self._port is not None:
            with contextlib.suppress(DriverError):
                self.stop()
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=2.0)
        self._close_port()

    def __enter__(self) -> SerialTriggerBox:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ---- reader thread -----------------------------------------------------------------------------------

    def _run(self) -> None:
        delay_s = self.config.reconnect_initial_s
        while not self._stop.is_set():
            port = self._port
            if port is None:
                if self._opener is None or self._stop.wait(delay_s):
                    return
                delay_s = min(delay_s * 2, self.config.reconnect_max_s)
                self._try_reconnect()
                continue
            try:
                chunk = port.read(max(1, port.in_waiting))
            except Exception as err:  # serial.SerialException / OSError: the port went away
                self._lost(err)
                delay_s = self.config.reconnect_initial_s
                continue
            if chunk:
                self._feed(chunk, time.monotonic_ns())

    def _lost(self, err: BaseException) -> None:
        if self._stop.is_set():
            return
        self._stats["disconnects"] += 1
        self._stats["last_error"] = str(err) or type(err).__name__
        self._stats["running"] = False
        self._log.warning("trigger box %s lost: %s; reconnecting with backoff", self.url, err)
        self._close_port()

    def _close_port(self) -> None:
        with self._write_lock:
            port, self._port = self._port, None
        if port is not None:
            with contextlib.suppress(Exception):
                port.close()
        self._buf = b""

    def _try_reconnect(self) -> None:
        assert self._opener is not None
        try:
            port = self._opener()
        except Exception as err:  # still unplugged
            self._stats["last_error"] = str(err) or type(err).__name__
            return
        with self._write_lock:
            self._port = port
        self._stats["reconnects"] += 1
        self._log.warning("trigger box %s reconnected", self.url)
        # The reader thread cannot wait for replies it reads itself: send and let _on_reply record the answers.
        with contextlib.suppress(DriverError):
            self._write("VERSION?")
            if self._want_running:
                self._stats["last_seq"] = None
                self._last_t_us = -1
                self._write(f"START {self._rate_hz:g}")

    def _feed(self, chunk: bytes, t_host_ns: int) -> None:
        self._buf += chunk
        *lines, self._buf = self._buf.split(b"\n")
        if len(self._buf) > MAX_LINE_BYTES:
            self._buf = b""
            self._garbage(b"(overlong line)")
        for raw in lines:
            self._on_line(raw.strip(), t_host_ns)

    def _on_line(self, raw: bytes, t_host_ns: int) -> None:
        if not raw:
            return
        try:
            line = raw.decode("ascii")
        except UnicodeDecodeError:
            self._garbage(raw)
            return
        if line.startswith("T "):
            parts = line.split()
            if len(parts) == 3 and parts[1].isdigit() and parts[2].isdigit():
                self._on_pulse(int(parts[1]), int(parts[2]), t_host_ns)
                return
        elif line.startswith(("OK", "ERR")):
            self._on_reply(line)
            return
        self._garbage(raw)

    def _garbage(self, raw: bytes) -> None:
        if self._stats["garbage_lines"] == 0:
            self._log.warning("garbage from trigger box %s: %r (counting further ones)", self.url, raw[:40])
        self._stats["garbage_lines"] += 1

    def _on_reply(self, line: str) -> None:
        words = line.split()
        if line.startswith("OK VERSION"):
            self._stats["firmware"] = " ".join(words[2:])
        elif line.startswith("OK START"):
            self._stats["running"] = True
        elif line.startswith("OK STOP"):
            self._stats["running"] = False
        with contextlib.suppress(queue.Full):
            self._replies.put_nowait(line)

    def _on_pulse(self, seq: int, t_box_us: int, t_host_ns: int) -> None:
        """Check the sequence and the box clock, then queue the pulse (oldest dropped when full)."""
        last = self._stats["last_seq"]
        if last is not None:
            expected = last + 1
            if seq > expected:
                self._stats["seq_gaps"] += 1
                self._stats["missed_pulses"] += seq - expected
                self._stats["last_gap"] = {"expected": expected, "got": seq}
                self._log.warning("trigger box %s skipped pulses %d..%d", self.url, expected, seq - 1)
            elif seq < expected:
                self._stats["seq_restarts"] += 1
                self._last_t_us = -1
                self._log.warning("trigger box %s restarted its sequence at %d", self.url, seq)
        if t_box_us <= self._last_t_us:
            self._stats["time_backwards"] += 1
            return
        self._stats["last_seq"] = seq
        self._last_t_us = t_box_us
        self._last_pulse_ns = t_host_ns
        self._stats["pulses"] += 1
        self._stats["running"] = True
        with self._pulse_ready:
            if len(self._pulses) == self._pulses.maxlen:
                self._stats["dropped_pulses"] += 1
            self._pulses.append(TriggerPulse(seq=seq, t_box_us=t_box_us, t_host_ns=t_host_ns))
            self._pulse_ready.notify()


class FreeRunTrigger:
    """No trigger box: software ticks on `time.monotonic_ns()`. Not hardware-synchronised, and says so."""

    def __init__(self, config: FreeRunTriggerConfig | None = None) -> None:
        self.config = config or FreeRunTriggerConfig()
        self._rate_hz = self.config.rate_hz
        self._running = False
        self._seq = 0
        self._t0_ns = 0
        self._stop = threading.Event()

    def start(self, rate_hz: float) -> None:
        if not 0.0 < rate_hz <= 2000.0:
            raise DriverError("free-run trigger", f"rate {rate_hz} Hz is out of range (0, 2000]")
        self._rate_hz = float(rate_hz)
        self._seq = 0
        self._t0_ns = time.monotonic_ns()
        self._running = True

    def stop(self) -> None:
        self._running = False

    def read_pulse(self, timeout_s: float = 1.0) -> TriggerPulse | None:
        """The next software tick, waiting for its time; None if not started or it is more than `timeout_s` off."""
        if not self._running:
            self._stop.wait(timeout_s)
            return None
        due_ns = self._t0_ns + round(self._seq * 1e9 / self._rate_hz)
        wait_s = (due_ns - time.monotonic_ns()) / 1e9
        if wait_s > timeout_s:
            self._stop.wait(timeout_s)
            return None
        if wait_s > 0:
            self._stop.wait(wait_s)
        pulse = TriggerPulse(
            seq=self._seq, t_box_us=(due_ns - self._t0_ns) // 1000, t_host_ns=time.monotonic_ns()
        )
        self._seq += 1
        return pulse

    def status(self) -> dict[str, Any]:
        return {
            "kind": "free-run",
            "url": "",
            "connected": False,
            "synchronised": False,
            "reason": "no trigger box configured: cameras free-run and frames are matched by host time, "
            "not hardware-synchronised",
            "running": self._running,
            "rate_hz": self._rate_hz,
            "pulses": self._seq,
        }

    def close(self) -> None:
        self._running = False
        self._stop.set()


def list_serial_ports() -> list[dict[str, str]]:
    """Serial ports pyserial sees (USB CDC-ACM, FTDI, UARTs), with their USB description where known."""
    from serial.tools import list_ports

    return [
        {"path": p.device, "url": p.device, "description": p.description or "", "hwid": p.hwid or ""}
        for p in sorted(list_ports.comports(), key=lambda p: p.device)
    ]
