"""Waiting in tests on a condition with a deadline, instead of sleeping a fixed time and hoping."""

from __future__ import annotations

import asyncio
import inspect
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar, overload

T = TypeVar("T")
POLL_S = 0.05


def wait_until(
    predicate: Callable[[], T | None],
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


@overload
async def wait_until_async(
    predicate: Callable[[], Awaitable[T]], timeout_s: float, what: str, *, poll_s: float = POLL_S
) -> T: ...


@overload
async def wait_until_async(
    predicate: Callable[[], T], timeout_s: float, what: str, *, poll_s: float = POLL_S
) -> T: ...


async def wait_until_async(
    predicate: Callable[[], Any], timeout_s: float, what: str, *, poll_s: float = POLL_S
) -> Any:
    """`wait_until` inside an event loop: polls with `asyncio.sleep`, so the loop's other tasks (readers,
    callbacks) run meanwhile. `predicate` may be a coroutine function (an HTTP status read)."""
    end = time.monotonic() + timeout_s
    while True:
        value = predicate()
        if inspect.isawaitable(value):
            value = await value
        if value:
            return value
        if time.monotonic() >= end:
            raise AssertionError(f"{what}: not met within {timeout_s:g} s")
        await asyncio.sleep(poll_s)
