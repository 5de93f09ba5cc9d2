"""Benchmark: mock frame rendering and marker detection speed, and centroid accuracy against the mock's truth.

    .venv/bin/python bench/detect_render.py [--frames 300] [--threads 1] [--figure docs/img/mock_frame.png]

Prints render ms/frame, detect ms/frame (752×480, paper rig, walk scene, one core by default) and the centroid
error of isolated markers (not touching another marker in the image). `--figure` also writes the README picture:
a rendered frame with the detections drawn and a 3× inset of the actor.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np
from scipy.optimize import linear_sum_assignment

from appliance.commands.render import overlay_image
from drivers.mock import MockRenderer
from mvcap.detection import detect_blobs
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
    image = renderer.render(camera, frame)
    drawn = overlay_image(image, detect_blobs(image, camera, frame, 0), renderer.truth_px(camera, frame))
    truth = renderer.truth_px(camera, frame)
    cx, cy = np.nanmean(truth, axis=0).round().astype(int)
    crop = drawn[max(cy - 70, 0) : cy + 70, max(cx - 55, 0) : cx + 55]
    inset = cv2.resize(crop, None, fx=3, fy=3, interpolation=cv2.INTER_NEAREST)
    h, w = inset.shape[:2]
    drawn[8 : 8 + h, -8 - w : -8] = inset
    cv2.rectangle(drawn, (drawn.shape[1] - 9 - w, 7), (drawn.shape[1] - 8, 8 + h), (200, 200, 200), 1)
    cv2.putText(drawn, "3x", (drawn.shape[1] - w, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (200, 200, 200), 1)
    cv2.imwrite(path, drawn)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300, help="scene frames (× 8 cameras)")
    parser.add_argument("--threads", type=int, default=1, help="OpenCV threads (1 = one core)")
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
    if args.figure:
        figure(renderer, args.figure)
        print(f"figure written to {args.figure}")


if __name__ == "__main__":
    main()
