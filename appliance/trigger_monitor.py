"""The trigger box as the appliance runs it: opened from the config, read on its own thread, reported.

Owns `TriggerMonitor` (opens the box named by `[trigger] url`, or the software emulator for `emulator://`; counts
its pulses on the `trigger` thread; a box that cannot open is reported, and capture goes on without hardware
sync) and its frozen snapshot `TriggerStatus`. NOT here: the wire protocol and the box's counters
(`drivers.trigger`), matching pulses to frames (`appliance.capture`).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from appliance.config import AppConfig
from drivers.base import TriggerBox
from mvcap.errors import MvcapError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TriggerGap:
    """A jump in the box's pulse sequence: the sequence expected and the one that came."""

    expected: int
    got: int


def _int(value: Any) -> int | None:
    return None if value is None else int(value)


def _float(value: Any) -> float | None:
    return None if value is None else float(value)


def _str(value: Any) -> str | None:
    return None if value is None else str(value)


@dataclass(frozen=True)
class TriggerStatus:
    """Trigger / sync state. Without a box only kind, synchronised, reason and rate_hz are set."""

    kind: str
    synchronised: bool
    reason: str | None
    rate_hz: float | None
    url: str | None = None
    connected: bool | None = None
    running: bool | None = None
    firmware: str | None = None
    pulses: int | None = None
    last_seq: int | None = None
    last_pulse_age_s: float | None = None
    missed_pulses: int | None = None
    seq_gaps: int | None = None
    last_gap: TriggerGap | None = None
    seq_restarts: int | None = None
    time_backwards: int | None = None
    dropped_pulses: int | None = None
    garbage_lines: int | None = None
    box_errors: int | None = None
    reconnects: int | None = None
    disconnects: int | None = None
    last_error: str | None = None

    @classmethod
    def from_box(cls, st: Mapping[str, Any], reason: str | None = None) -> TriggerStatus:
        """From a `TriggerBox.status()` (`drivers.trigger` documents its keys); `reason` overrides its own."""
        gap = st.get("last_gap")
        return cls(
            kind=str(st.get("kind", "serial")),
            synchronised=bool(st.get("synchronised", False)),
            reason=reason if reason is not None else _str(st.get("reason")),
            rate_hz=_float(st.get("rate_hz")),
            url=_str(st.get("url")),
            connected=None if st.get("connected") is None else bool(st["connected"]),
            running=None if st.get("running") is None else bool(st["running"]),
            firmware=_str(st.get("firmware")),
            pulses=_int(st.get("pulses")),
            last_seq=_int(st.get("last_seq")),
            last_pulse_age_s=_float(st.get("last_pulse_age_s")),
            missed_pulses=_int(st.get("missed_pulses")),
            seq_gaps=_int(st.get("seq_gaps")),
            last_gap=TriggerGap(int(gap["expected"]), int(gap["got"])) if isinstance(gap, Mapping) else None,
            seq_restarts=_int(st.get("seq_restarts")),
            time_backwards=_int(st.get("time_backwards")),
            dropped_pulses=_int(st.get("dropped_pulses")),
            garbage_lines=_int(st.get("garbage_lines")),
            box_errors=_int(st.get("box_errors")),
            reconnects=_int(st.get("reconnects")),
            disconnects=_int(st.get("disconnects")),
            last_error=_str(st.get("last_error")),
        )


class TriggerMonitor:
    """Runs the trigger box (if any) on its own thread (`trigger`) and reports its state."""

    def __init__(self, config: AppConfig) -> None:
        self._config = config
        self._box: TriggerBox | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.pulses = 0
        self.error: str | None = None

    def start(self) -> None:
        cfg = self._config.trigger
        if cfg is None:
            return
        from drivers.registry import open_trigger_box

        try:
            self._box = open_trigger_box(
                cfg.url, {"baudrate": cfg.baudrate, "rate_hz": self._config.capture.fps_hz}
            )
            self._box.start(self._config.capture.fps_hz)
        except MvcapError as err:
            self.error = str(err)
            log.warning("trigger box %s: %s; capturing without hardware sync", cfg.url, err)
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="trigger", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        box = self._box
        while box is not None and not self._stop.is_set():
            if box.read_pulse(0.2) is not None:
                self.pulses += 1

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        box, self._box = self._box, None
        if box is not None:
            try:
                box.stop()
            except MvcapError as err:
                log.debug("trigger stop failed: %s", err)
            box.close()

    def status(self, unsynchronised_reason: str) -> TriggerStatus:
        """The box's status; without one, free-run for `unsynchronised_reason` (what the cameras' sync is)."""
        if self._box is not None:
            return TriggerStatus.from_box(self._box.status())
        reason = unsynchronised_reason
        if self._config.trigger is not None:
            reason = (
                f"trigger box {self._config.trigger.url} unavailable: {self.error}; not hardware-synchronised"
            )
        return TriggerStatus("free-run", False, reason, self._config.capture.fps_hz)
