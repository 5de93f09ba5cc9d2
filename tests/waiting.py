"""Waiting in tests on a condition with a deadline, instead of sleeping a fixed time and hoping."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")
POLL_S = 0.05


def wait_until(
    predicate: Callable[[], T],
    timeout_s: float,
    what: str,
    *,
    poll_s: float = POLL_S,
    ignore: tuple[type[BaseException], ...] = (),
) -> T:
    """The first truthy value of `predicate()`, polled every `poll_s` until `timeout_s`; else AssertionError
    naming `what`. Exceptions of the `ignore` types count as "not yet" (a DOM mid-update, a server starting)."""
    end = time.monotonic() + timeout_s
    while True:
        try:
            value = predicate()
            if value:
                return value
        except ignore:
            pass  # not yet
        if time.monotonic() >= end:
            raise AssertionError(f"{what}: not met within {timeout_s:g} s")
        time.sleep(poll_s)
