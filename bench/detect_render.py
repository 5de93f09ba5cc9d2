"""Benchmark: mock frame rendering and marker detection speed, and centroid accuracy against the mock's truth.

    .venv/bin/python bench/detect_render.py [--frames 300] [--threads 1] [--sets 40] [--set-threads 1,2]
        [--figure docs/img/mock_frame.png]

Prints render ms/frame, detect ms/frame (752×480, paper rig, walk scene, one core by default) and the centroid
error of isolated markers (not touching another marker in the image); then frame sets of the 8 cameras per
second through `FrameSetDetector` for each `--set-threads` count, measured interleaved (1, 2, 2, 1, ...), with
the CPU time per set and, for scale, how much faster GIL-free work (sha256) runs on 2 threads than on 1 at the
same moments: on a shared machine that is the spare core actually there. `--figure` also writes the README
picture: a rendered frame with the detections drawn and a 3× inset of the actor.
"""

from __future__ import annotations

import argparse
import hashlib
import threading
import time

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from drivers.mock import MockRenderer
from mvcap.detection import FrameSetDetector, detect_blobs
from mvcap.overlay import overlay_image
from mvcap.presets import make_preset
from mvcap.world import get_scene


def _errors(truth: np.ndarray, xy: np.ndarray) -> tuple[list[float], int, int]:
    """Errors of isolated markers, how many isolated markers there were and how many were found."""
    truth = truth[np.isfinite(truth[:, 0])]
    if len(truth) == 0:
        return [], 0, 0
    sep = np.linalg.norm(truth[:, None] - truth[None], axis=2)
    np.fill_diagonal(sep, np.inf)
    alone = sep.min(axis=1) > 8
    if len(xy) == 0:
        return [], int(alone.sum()), 0
    dist = np.linalg.norm(truth[:, None] - xy[None], axis=2)
    rows, cols = linear_sum_assignment(dist)
    good = alone[rows] & (dist[rows, cols] < 1.0)
    return dist[rows, cols][good].tolist(), int(alone.sum()), int(good.sum())


def figure(renderer: MockRenderer, path: str, camera: int = 3, frame: int = 100) -> None:
    """The frame with detections circled, beside a zoomed crop of the actor with each centroid crossed."""
    image = renderer.render(camera, frame)
    blobs = detect_blobs(image, camera, frame, 0)
    none = np.zeros((0, 2))
    full = overlay_image(image, blobs, none)
    truth = renderer.truth_px(camera, frame)
    lo, hi = np.nanmin(truth, axis=0), np.nanmax(truth, axis=0)
    height = int(hi[1] - lo[1] + 40)
    zoom = image.shape[0] / height
    width = int(max(hi[0] - lo[0] + 30, 110))
    x0 = int(max((lo[0] + hi[0]) / 2 - width / 2, 0))
    y0 = int(min(max((lo[1] + hi[1]) / 2 - height / 2, 0), image.shape[0] - height))
    crop = image[y0 : y0 + height, x0 : x0 + width]
    big = cv2.resize(crop, (round(width * zoom), image.shape[0]), interpolation=cv2.INTER_NEAREST)
    zoomed = cv2.cvtColor(big, cv2.COLOR_GRAY2BGR)
    for (x, y), r, merged in zip(
        blobs.xy_px.tolist(), blobs.radius_px.tolist(), blobs.merged.tolist(), strict=True
    ):
        u, v = (x - x0 + 0.5) * zoom - 0.5, (y - y0 + 0.5) * zoom - 0.5
        colour = (0, 165, 255) if merged else (0, 220, 0)
        cv2.circle(
            zoomed, (round(u * 16), round(v * 16)), round((r + 2.5) * zoom * 16), colour, 1, cv2.LINE_AA, 4
        )
        for du, dv in ((4, 0), (0, 4)):
            p0 = (round((u - du) * 16), round((v - dv) * 16))
            p1 = (round((u + du) * 16), round((v + dv) * 16))
            cv2.line(zoomed, p0, p1, (40, 40, 255), 1, cv2.LINE_AA, 4)
    cv2.rectangle(full, (x0, y0), (x0 + width, y0 + height), (200, 200, 200), 1)
    cv2.putText(
        zoomed,
        f"{zoom:.1f}x, + = centroid",
        (8, zoomed.shape[0] - 10),
        cv2.FONT_HERSHEY_SIMPLEX,
        0.55,
        (200, 200, 200),
        1,
    )
    cv2.putText(full, f"camera {renderer.rig.cameras[camera].name}, walk frame {frame}: {len(blobs)} blobs",
                (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (200, 200, 200), 1)  # fmt: skip
    gap = np.full((full.shape[0], 4, 3), 90, np.uint8)
    cv2.imwrite(path, np.hstack([full, gap, zoomed[: full.shape[0]]]))


def _gil_free_speedup(data: bytes = b"x" * (1 << 18), n: int = 40) -> float:
    """How much faster two threads hash than one right now (≈ 2 on two idle cores)."""

    def work() -> None:
        for _ in range(n):
            hashlib.sha256(data).digest()

    t0 = time.perf_counter()
    work()
    work()
    t1 = time.perf_counter()
    threads = [threading.Thread(target=work) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return (t1 - t0) / (time.perf_counter() - t1)


def frame_sets(renderer: MockRenderer, keys: range, thread_counts: list[int], repeats: int = 12) -> None:
    """Sets/s of FrameSetDetector over the 8 cameras' frames of scene frames `keys`, per thread count."""
    sets = [[renderer.render(c, k) for c in range(8)] for k in keys]
    rates: dict[int, list[float]] = {n: [] for n in thread_counts}
    cpu_ms: dict[int, list[float]] = {n: [] for n in thread_counts}
    spare = []
    detectors = {n: FrameSetDetector(n) for n in thread_counts}
    try:
        for rep in range(repeats):
            for n in thread_counts if rep % 2 == 0 else thread_counts[::-1]:
                c0, t0 = time.process_time(), time.perf_counter()
                for k, images in zip(keys, sets, strict=True):
                    detectors[n].detect(images, range(8), k, 0)
                t1, c1 = time.perf_counter(), time.process_time()
                rates[n].append(len(sets) / (t1 - t0))
                cpu_ms[n].append((c1 - c0) / len(sets) * 1e3)
            spare.append(_gil_free_speedup())
    finally:
        for d in detectors.values():
            d.close()
    base = np.array(rates[thread_counts[0]])
    print(f"frame sets (8 x 752x480), {len(sets)} sets x {repeats} interleaved runs; "
          f"GIL-free work ran {np.median(spare):.2f}x faster on 2 threads meanwhile")  # fmt: skip
    for n in thread_counts:
        r = np.array(rates[n])
        print(f"  FrameSetDetector({n}): median {np.median(r):.0f} sets/s (best {r.max():.0f}), "
              f"CPU {np.median(cpu_ms[n]):.2f} ms/set, x{np.median(r / base):.2f} vs {thread_counts[0]} thread(s)")  # fmt: skip


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="scene frames (× 8 cameras)")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (1 = one core)")
    parser.add_argument(
        "--sets", type=int, default=40, help="frame sets for the FrameSetDetector runs (0: skip)"
    )
    parser.add_argument("--set-threads", default="1,2", help="FrameSetDetector thread counts to compare")
    parser.add_argument("--figure", default="", help="also write the README picture here")
    args = parser.parse_args()
    cv2.setNumThreads(args.threads)
    scene = get_scene("walk")
    renderer = MockRenderer(make_preset("paper"), scene, seed=0)
    for c in range(8):
        renderer.prepare(c)
    render_s, detect_s, errors = [], [], []
    isolated = found = 0
    step = max(1, scene.n_frames // args.frames)
    for k in range(0, scene.n_frames, step)[: args.frames]:
        for c in range(8):
            t0 = time.perf_counter()
            image = renderer.render(c, k)
            t1 = time.perf_counter()
            blobs = detect_blobs(image, c, k, 0)
            t2 = time.perf_counter()
            render_s.append(t1 - t0)
            detect_s.append(t2 - t1)
            e, n_alone, n_found = _errors(renderer.truth_px(c, k), blobs.xy_px)
            errors += e
            isolated += n_alone
            found += n_found
    r, d, err = np.array(render_s) * 1e3, np.array(detect_s) * 1e3, np.array(errors)
    print(f"frames: {len(r)} (752x480, paper rig, walk scene), cv2 threads {args.threads}")
    print(f"render: median {np.median(r):.3f} ms/frame, p99 {np.percentile(r, 99):.3f} ms")
    print(f"detect: median {np.median(d):.3f} ms/frame, p99 {np.percentile(d, 99):.3f} ms")
    print(f"centroid error (isolated markers): mean {err.mean():.4f} px, p99 {np.percentile(err, 99):.4f} px, "
          f"max {err.max():.4f} px; found {found}/{isolated}")  # fmt: skip
    if args.sets > 0:
        frame_sets(
            renderer,
            range(0, scene.n_frames, step)[: args.sets],
            [int(n) for n in args.set_threads.split(",")],
        )
    if args.figure:
        figure(renderer, args.figure)
        print(f"figure written to {args.figure}")


if __name__ == "__main__":
    main()
