"""Detection of frame sets in worker processes, the frames in shared memory: the offline path on every core.

Owns `SharedFrameDetector`: a ring of frame-set slots in one `multiprocessing.shared_memory` block, and
worker processes that each attach it once, detect the frames of the slot they are handed (`detect_blobs`,
the compiled kernel when it is active) and send back only the blobs (`Blobs2D.to_bytes`, a few hundred bytes a
camera). A frame is written once into its slot by the caller and read in place by the worker: never pickled.
While the workers detect the next sets the calling process fuses the last one, so the offline path keeps
two cores busy. Results come back in submission order.

Not here: what is done with the blobs (`appliance.offline.run_offline`), the detection rules
(`mvcap.detection`). Live capture detects in its capture-node processes (`appliance.nodes`).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
from collections import deque
from collections.abc import Iterable, Iterator, Sequence
from multiprocessing.connection import Connection
from multiprocessing.shared_memory import SharedMemory
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvcap.detection import DetectionConfig
from mvcap.errors import ConfigError
from mvcap.messages import Blobs2D

log = logging.getLogger(__name__)

ImageU8 = NDArray[np.uint8]
FrameSet = tuple[int, int, Sequence[ImageU8]]
"""(frame index, sensor time ns, one (H, W) uint8 image per camera)."""


def _worker(
    conn: Connection, shm_name: str, shape: tuple[int, int, int, int], ids: list[int], cfg: DetectionConfig
) -> None:
    """A worker process: attach the slots, warm the kernels, then detect slot after slot until told to stop."""
    from mvcap import kernels
    from mvcap.detection import detect_blobs

    kernels.warm_up(capture_only=True)
    shm = SharedMemory(name=shm_name)
    try:
        slots = np.ndarray(shape, np.uint8, buffer=shm.buf)
        conn.send(("ready", os.getpid()))
        while True:
            task = conn.recv()
            if task is None:
                break
            slot, frame_index, t_ns = task
            out = [
                detect_blobs(slots[slot, c], cid, frame_index, t_ns, cfg).to_bytes()
                for c, cid in enumerate(ids)
            ]
            conn.send((slot, out))
        del slots
    finally:
        shm.close()


class SharedFrameDetector:
    """`n_workers` detection processes (default: the machine's cores) over a ring of frame-set slots.

    `camera_ids` (C,) and `image_shape` (H, W) fix the slots' layout; every set must match it. A context
    manager; `close()` stops the workers and frees the shared memory."""

    def __init__(
        self,
        camera_ids: Sequence[int],
        image_shape: tuple[int, int],
        n_workers: int | None = None,
        config: DetectionConfig | None = None,
    ) -> None:
        n = (os.cpu_count() or 1) if n_workers is None else int(n_workers)
        if n < 1:
            raise ConfigError(f"SharedFrameDetector: n_workers must be ≥ 1, got {n_workers}")
        self.ids = [int(c) for c in camera_ids]
        h, w = (int(v) for v in image_shape)
        if not self.ids or h < 1 or w < 1:
            raise ConfigError(
                f"SharedFrameDetector: need cameras and an image size, got {self.ids}, {image_shape}"
            )
        self.n_slots = 2 * n + 1  # each worker one in hand and one queued, and one the caller fills
        self.shape = (self.n_slots, len(self.ids), h, w)
        self._shm = SharedMemory(create=True, size=int(np.prod(self.shape)))
        self._slots: NDArray[np.uint8] = np.ndarray(self.shape, np.uint8, buffer=self._shm.buf)
        ctx = mp.get_context("spawn")  # no fork of a process that may hold threads
        self._conns: list[Connection] = []
        self._procs: list[Any] = []
        try:
            for i in range(n):
                parent, child = ctx.Pipe()
                proc = ctx.Process(
                    target=_worker,
                    args=(child, self._shm.name, self.shape, self.ids, config or DetectionConfig()),
                    name=f"mvcap-detect:{i}",
                    daemon=True,
                )
                proc.start()
                child.close()
                self._conns.append(parent)
                self._procs.append(proc)
            for i, conn in enumerate(self._conns):
                try:
                    conn.recv()  # "ready": attached and warmed up
                except EOFError:
                    self._procs[i].join(timeout=5)
                    raise RuntimeError(
                        f"SharedFrameDetector: detection worker {i} ended before it was ready (exit code "
                        f"{self._procs[i].exitcode}); its error is on stderr. A script that starts workers "
                        "needs its main code under `if __name__ == '__main__':` (they are spawned)"
                    ) from None
        except BaseException:
            self.close()
            raise
        self._closed = False

    def detect_sets(self, sets: Iterable[FrameSet]) -> Iterator[tuple[int, list[Blobs2D]]]:
        """(frame index, blobs per camera) of each set, in order; up to 2 sets per worker in flight."""
        free = deque(range(self.n_slots))
        pending: deque[tuple[int, int, int]] = deque()  # (worker, slot, frame index) in submission order
        n_workers = len(self._conns)
        for k, (frame_index, t_ns, images) in enumerate(sets):
            if not free:
                yield self._collect(pending, free)
            slot = free.popleft()
            self._fill(slot, images, frame_index)
            worker = k % n_workers
            self._conns[worker].send((slot, frame_index, t_ns))
            pending.append((worker, slot, frame_index))
            if len(pending) >= 2 * n_workers:
                yield self._collect(pending, free)
        while pending:
            yield self._collect(pending, free)

    def _fill(self, slot: int, images: Sequence[ImageU8], frame_index: int) -> None:
        if len(images) != len(self.ids):
            raise ConfigError(
                f"SharedFrameDetector: frame set {frame_index} has {len(images)} images for {len(self.ids)} cameras"
            )
        for c, img in enumerate(images):
            if img.shape != self.shape[2:] or img.dtype != np.uint8:
                raise ConfigError(
                    f"SharedFrameDetector: camera {self.ids[c]} frame {frame_index} is {img.dtype} {img.shape}, "
                    f"the slots hold uint8 {self.shape[2:]}"
                )
            self._slots[slot, c] = img  # the one copy: into shared memory

    def _collect(self, pending: deque[tuple[int, int, int]], free: deque[int]) -> tuple[int, list[Blobs2D]]:
        worker, slot, frame_index = pending.popleft()
        got_slot, raw = self._conns[worker].recv()  # a worker answers its tasks in order
        if got_slot != slot:
            raise RuntimeError(f"detection worker {worker} answered slot {got_slot}, expected {slot}")
        free.append(slot)
        return frame_index, [Blobs2D.from_bytes(b) for b in raw]

    def close(self) -> None:
        """Stop the workers and free the shared memory. Idempotent."""
        if getattr(self, "_closed", False):
            return
        self._closed = True
        for conn in self._conns:
            with contextlib.suppress(BrokenPipeError, OSError):  # a worker already gone
                conn.send(None)
        for proc in self._procs:
            proc.join(timeout=5)
            if proc.is_alive():
                log.warning("detection worker %s did not stop; terminating it", proc.name)
                proc.terminate()
        for conn in self._conns:
            conn.close()
        del self._slots
        self._shm.close()
        self._shm.unlink()

    def __enter__(self) -> SharedFrameDetector:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
