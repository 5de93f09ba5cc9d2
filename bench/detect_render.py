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
