"""The internal bus from the pipeline thread to its readers (WebSocket clients, tests, the bench).

Owns `Bus` and `Subscription`: `publish()` is called from any thread and never blocks; every subscriber has
its own bounded queue that drops its oldest item (and counts it) when the subscriber falls behind, so a slow or
stalled WebSocket client slows neither the pipeline nor the other clients. A subscriber reads with `await
sub.get()` (asyncio) or `sub.get_blocking()` (threads). NOT here: what the items are or how they are sent.
"""

from __future__ import annotations

import asyncio
import threading
from collections import deque
from collections.abc import Callable
from typing import Generic, TypeVar

T = TypeVar("T")


class Subscription(Generic[T]):
    """One reader's bounded queue (drop-oldest). Created by `Bus.subscribe()`."""

    def __init__(self, bus: Bus[T], maxsize: int) -> None:
        self._bus = bus
        self._items: deque[T] = deque(maxlen=maxsize)
        self._cond = threading.Condition()
        self._waiter: tuple[asyncio.AbstractEventLoop, asyncio.Future[None]] | None = None
        self.dropped = 0
        self.received = 0
        self.closed = False

    def _put(self, item: T) -> None:
        with self._cond:
            if len(self._items) == self._items.maxlen:
                self.dropped += 1  # deque(maxlen) discards the oldest on append
            self._items.append(item)
            self.received += 1
            self._cond.notify()
            waiter, self._waiter = self._waiter, None
        if waiter is not None:
            loop, fut = waiter
            loop.call_soon_threadsafe(_wake, fut)

    def get_nowait(self) -> T | None:
        with self._cond:
            return self._items.popleft() if self._items else None

    def get_blocking(self, timeout_s: float | None = None) -> T | None:
        """The next item, or None after `timeout_s` (or when closed)."""
        with self._cond:
            if not self._items and not self.closed:
                self._cond.wait(timeout_s)
            return self._items.popleft() if self._items else None

    async def get(self, timeout_s: float | None = None) -> T | None:
        """The next item, or None after `timeout_s` (or when closed)."""
        items = await self._wait(timeout_s, 1)
        return items[0] if items else None

    async def get_all(self, timeout_s: float | None = None) -> list[T]:
        """Every queued item, oldest first, once there is one: one wake-up for a burst, so a reader that was
        busy sending catches up in a single step. Empty after `timeout_s`, or at once when closed."""
        return await self._wait(timeout_s, None)

    async def _wait(self, timeout_s: float | None, n: int | None) -> list[T]:
        """Up to `n` items (None: all) once one is queued. A bare future woken by `_put` (and by a
        `call_later` timer only when `timeout_s` is given): `asyncio.wait_for` added a second future, a timer
        and two loop iterations to every item."""
        with self._cond:
            if not self._items:
                if self.closed:
                    return []
                loop = asyncio.get_running_loop()
                fut: asyncio.Future[None] = loop.create_future()
                self._waiter = (loop, fut)
            else:
                return self._pop(n)
        timer = None if timeout_s is None else loop.call_later(timeout_s, _wake, fut)
        try:
            await fut
        finally:
            if timer is not None:
                timer.cancel()
            with self._cond:
                if self._waiter is not None and self._waiter[1] is fut:
                    self._waiter = None
        with self._cond:
            return self._pop(n)

    def _pop(self, n: int | None) -> list[T]:
        """Pop up to `n` items (None: all), oldest first; the caller holds `_cond`."""
        items = self._items
        if n is None or n >= len(items):
            out = list(items)
            items.clear()
            return out
        return [items.popleft() for _ in range(n)]

    def close(self, *, stalled: bool = False) -> None:
        """Unsubscribe. `stalled`: the reader is being dropped for not keeping up (`Bus.stalled_disconnects`)."""
        if stalled and not self.closed:
            self._bus._count_stalled()
        self._bus._unsubscribe(self)
        with self._cond:
            self.closed = True
            self._cond.notify_all()
            waiter, self._waiter = self._waiter, None
        if waiter is not None:
            waiter[0].call_soon_threadsafe(_wake, waiter[1])

    def __enter__(self) -> Subscription[T]:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _wake(fut: asyncio.Future[None]) -> None:
    if not fut.done():
        fut.set_result(None)


class Bus(Generic[T]):
    """Fan-out of items to any number of subscribers; `publish` never blocks on a subscriber."""

    def __init__(self, default_maxsize: int = 64) -> None:
        self._subs: tuple[Subscription[T], ...] = ()
        self._listeners: tuple[Callable[[T], None], ...] = ()
        self._lock = threading.Lock()
        self.default_maxsize = default_maxsize
        self.published = 0
        self.stalled_disconnects = 0  # subscribers dropped because their reader stopped reading

    def _count_stalled(self) -> None:
        with self._lock:
            self.stalled_disconnects += 1

    def subscribe(self, maxsize: int | None = None) -> Subscription[T]:
        sub = Subscription(self, maxsize or self.default_maxsize)
        with self._lock:
            self._subs = (*self._subs, sub)
        return sub

    def listen(self, fn: Callable[[T], None]) -> Callable[[], None]:
        """Call `fn(item)` in every `publish`, on the publishing thread, just before the queues are filled (a
        queue's reader, once woken, takes the GIL): for an output that writes each item out at once, with no
        thread of its own to wake (the QTM RT server). `fn` must be quick and must neither block nor raise.
        Returns the function that stops the calls."""
        with self._lock:
            self._listeners = (*self._listeners, fn)

        def stop() -> None:
            with self._lock:
                self._listeners = tuple(f for f in self._listeners if f is not fn)

        return stop

    def _unsubscribe(self, sub: Subscription[T]) -> None:
        with self._lock:
            self._subs = tuple(s for s in self._subs if s is not sub)

    @property
    def subscriber_count(self) -> int:
        return len(self._subs)

    @property
    def dropped(self) -> int:
        """Items dropped so far across the current subscribers."""
        return sum(s.dropped for s in self._subs)

    def publish(self, item: T) -> None:
        self.published += 1
        for fn in self._listeners:  # first: waking a queue's reader hands it the GIL
            fn(item)
        for sub in self._subs:  # a snapshot tuple: subscribing concurrently is safe
            sub._put(item)
