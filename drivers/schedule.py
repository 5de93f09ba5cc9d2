"""The software trigger of cameras with no hardware line (mock, replay): frame k at t0 + k · period.

Owns `TriggerSchedule`: one schedule per frame rate (and epoch) in a process, shared by every such camera, so
cameras of one rate expose together and capture nodes given one epoch agree on trigger numbers.
NOT here: any camera (`drivers.mock`, `drivers.replay`), the serial trigger box (`drivers.trigger`).
"""

from __future__ import annotations

import threading
import time
from typing import ClassVar

from mvcap.errors import DeviceTimeoutError


class TriggerSchedule:
    """One trigger schedule per frame rate (and epoch): frame k is triggered at t0 + k · period, monotonic ns."""

    _lock: ClassVar[threading.Lock] = threading.Lock()
    _by_key: ClassVar[dict[tuple[int, int | None], TriggerSchedule]] = {}

    def __init__(self, period_ns: int, epoch_ns: int | None = None) -> None:
        self.period_ns = period_ns
        self.t0_ns = time.monotonic_ns() if epoch_ns is None else epoch_ns

    @classmethod
    def for_fps(cls, fps: float, epoch_ns: int | None = None) -> TriggerSchedule:
        """The schedule of this rate: shared by every software-triggered camera of the process, or fixed by
        `epoch_ns`."""
        key = (round(1e9 / fps), epoch_ns)
        with cls._lock:
            sched = cls._by_key.get(key)
            if sched is None:
                sched = cls._by_key[key] = cls(*key)
            return sched

    def t_ns(self, k: int) -> int:
        return self.t0_ns + k * self.period_ns

    def next_index(self, now_ns: int) -> int:
        """The first trigger at or after `now_ns` (0 before the epoch)."""
        return max(0, -(-(now_ns - self.t0_ns) // self.period_ns))

    def wait_for(
        self, k: int, timeout_s: float, device: str, fps: float, ready_after_ns: int = 0, max_lag: int = 4
    ) -> int:
        """Block until frame k is ready (`ready_after_ns` after its trigger: the exposure, for a sensor that
        reads out after it); return k, or the newest ready frame when the consumer is `max_lag` or more behind
        (the camera's buffer ring: the caller counts the frames skipped). `DeviceTimeoutError` naming `device`
        when frame k is further away than `timeout_s`."""
        now = time.monotonic_ns()
        newest = self.next_index(now - ready_after_ns) - 1
        if newest - k >= max_lag:
            return newest
        wait_s = (self.t_ns(k) + ready_after_ns - now) / 1e9
        if wait_s > timeout_s:
            time.sleep(max(timeout_s, 0.0))
            raise DeviceTimeoutError(device, f"no frame within {timeout_s:.3f} s (fps {fps})")
        if wait_s > 0:
            time.sleep(wait_s)
        return k
