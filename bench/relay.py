"""A delaying, dropping UDP relay between a capture node and its centre (this kernel has no `netem` qdisc).

Owns `UdpRelay`: listens on one local address, forwards every datagram from a client to the target after
`delay_ms` and the target's answers back to that client the same way, dropping each datagram with probability
`loss` (a seeded generator: the same run drops the same datagrams). Counters `forwarded` and `dropped`. Runs
two threads and stops on `close()`; bounded by `max_s` so a forgotten relay ends by itself. NOT here: what is
measured through it (`tests/test_cluster.py`, `bench.cluster`).
"""

from __future__ import annotations

import heapq
import random
import select
import socket
import threading
import time
from types import TracebackType


class UdpRelay:
    """Datagrams client ↔ target through `listen` (host, port), each delayed `delay_ms`, `loss` of them dropped."""

    def __init__(
        self,
        listen: tuple[str, int],
        target: tuple[str, int],
        delay_ms: float = 20.0,
        loss: float = 0.01,
        seed: int = 16,
        max_s: float = 600.0,
    ) -> None:
        self.target = target
        self.delay_s = delay_ms / 1e3
        self.loss = loss
        self.forwarded = 0
        self.dropped = 0
        self._rng = random.Random(seed)
        self._front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._front.bind(listen)
        self.address = self._front.getsockname()
        self._back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # one client: the node
        self._back.bind((listen[0], 0))
        self._client: tuple[str, int] | None = None
        self._queue: list[tuple[float, int, socket.socket, tuple[str, int] | None, bytes]] = []
        self._n = 0
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._end = time.monotonic() + max_s
        self._threads = [
            threading.Thread(target=self._read, name="relay:read", daemon=True),
            threading.Thread(target=self._send, name="relay:send", daemon=True),
        ]
        for t in self._threads:
            t.start()

    def _schedule(self, sock: socket.socket, to: tuple[str, int] | None, data: bytes) -> None:
        if self._rng.random() < self.loss:
            self.dropped += 1
            return
        with self._cond:
            self._n += 1
            heapq.heappush(self._queue, (time.monotonic() + self.delay_s, self._n, sock, to, data))
            self._cond.notify()

    def _read(self) -> None:
        while not self._stop.is_set() and time.monotonic() < self._end:
            ready, _, _ = select.select([self._front, self._back], [], [], 0.1)
            for sock in ready:
                data, addr = sock.recvfrom(65536)
                if sock is self._front:
                    self._client = addr
                    self._schedule(self._back, self.target, data)
                else:
                    self._schedule(self._front, None, data)  # to the client, known when it is sent
        self._stop.set()

    def _send(self) -> None:
        while not self._stop.is_set():
            with self._cond:
                wait = self._queue[0][0] - time.monotonic() if self._queue else 0.1
                if wait > 0:
                    self._cond.wait(min(wait, 0.1))
                    continue
                _, _, sock, to, data = heapq.heappop(self._queue)
            dest = to or self._client
            if dest is not None:
                try:
                    sock.sendto(data, dest)
                    self.forwarded += 1
                except OSError:
                    self.dropped += 1

    def close(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(1.0)
        self._front.close()
        self._back.close()

    def __enter__(self) -> UdpRelay:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
