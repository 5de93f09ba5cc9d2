"""The host clocks: how a take dates its monotonic sensor times on the Unix epoch."""

from __future__ import annotations

import time


def monotonic_epoch_offset_ns() -> int:
    """Unix-epoch ns − monotonic ns now (the wall clock read between two monotonic reads, their midpoint):
    what a live take adds to its sensor times (the host's monotonic clock) to date them."""
    before = time.monotonic_ns()
    wall = time.time_ns()
    after = time.monotonic_ns()
    return wall - (before + after) // 2
