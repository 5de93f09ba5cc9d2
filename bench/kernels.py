"""Benchmark: each compiled kernel (`mvcap.kernels`, numba) against its NumPy reference, µs per call.

    .venv/bin/python -m bench.kernels [--repeats 5]

Detection of one 752×480 mock frame (8 paper cameras, walk scene), undistortion of 8 cameras × 25 blobs (a
radial k1, k2 rig), the 8-view triangulation of 25 points (DLT + one Gauss–Newton step; weighted, with the
covariance, as `nview` calls it), the α-β filter's predict + update for 25 markers and `nview`'s gating and
assignment (Steps 2–3) of 25 tracked markers in 8 cameras. CPU time per call
(`time.process_time`), median of `--repeats` runs; the figures for docs/DEVELOPING.md.

    .venv/bin/python -m bench.kernels --fusion [--repeats 8]

`nview` fusion from 2D (`mvcap bench`'s walk data: 8 paper cameras, 25 markers) with every kernel, with none
(the NumPy reference), and with each group of `nview`'s kernels switched back to its reference (the group's
modules see `kernels.active()` False), interleaved: each frame set's least wall time over the repeats, µs per
set. What each group buys, in one process, on the same sets.
"""

from __future__ import annotations

import argparse
import importlib
import time
import types
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drivers.mock import MockRenderer
from fusion.filter import AlphaBetaFilter
from fusion.tracker import Tracker
from mvcap import kernels
from mvcap.detection import detect_blobs
from mvcap.geometry import Camera, Rig, RigTriangulator, Undistorter
from mvcap.presets import make_preset
from mvcap.world import Scene, get_scene


def _per_call_us(fn: Callable[[], object], n: int, repeats: int) -> float:
    runs = []
    for _ in range(repeats):
        t0 = time.process_time()
        for _ in range(n):
            fn()
        runs.append((time.process_time() - t0) / n * 1e6)
    return float(np.median(runs))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--fusion", action="store_true", help="nview from 2D, each kernel group switched off")
    args = parser.parse_args()
    print(f"warm-up (load or compile every kernel): {kernels.warm_up():.2f} s")
    if args.fusion:
        _fusion_groups(args.repeats)
        return
    rig = make_preset("paper")
    scene = get_scene("walk")
    renderer = MockRenderer(rig, scene, seed=0)
    images = [renderer.render(c, k) for k in range(100, 130) for c in range(len(rig.cameras))]
    it = iter(range(10**9))
    lens = [
        Camera(c.name, c.id, c.image_size, c.K, np.array([-0.2, 0.05, 0, 0, 0]), c.R, c.t_mm)
        for c in rig.cameras
    ]
    und = Undistorter(lens)
    p = scene.positions_mm[100]
    uv = [c.project(p) for c in lens]
    tri = RigTriangulator(lens)
    grid = np.stack(uv)
    cams = tri.dlt
    xy = np.stack([c.undistort(u) for c, u in zip(lens, uv, strict=True)])  # (C, N, 2)
    coef = cams.coefficients(np.transpose(xy, (1, 0, 2)))
    w = np.ones((len(p), len(lens)))
    filt = AlphaBetaFilter(len(p))
    seen = np.ones(len(p), bool)
    assign_2d = _gating_case(rig, scene, images)
    cases: list[tuple[str, Callable[[], object], int]] = [
        ("detection, one 752×480 frame", lambda: detect_blobs(images[next(it) % len(images)], 0, 0, 0), 200),
        ("undistortion, 8 cameras × 25 blobs", lambda: und.normalized(uv), 2000),
        ("triangulation, 25 points × 8 views, + Gauss–Newton", lambda: tri.triangulate(grid, True), 2000),
        ("triangulation weighted + covariance (nview)", lambda: cams.solve_weighted(coef, w, 1e-9), 2000),
        ("α-β filter predict + update, 25 markers", lambda: (filt.predict(), filt.update(p, seen)), 2000),
        ("nview gating + assignment, 25 markers × 8 cameras (`_assign_2d`)", assign_2d, 2000),
    ]
    print("| kernel | NumPy reference µs | numba µs | speed-up |")
    print("|---|---|---|---|")
    for name, fn, n in cases:
        with kernels.use("numpy"):
            ref = _per_call_us(fn, n, args.repeats)
        with kernels.use("numba"):
            out = _per_call_us(fn, n, args.repeats)
        print(f"| {name} | {ref:.1f} | {out:.1f} | {ref / out:.1f}× |")


def _gating_case(rig: Rig, scene: Scene, images: list[NDArray[np.uint8]]) -> Callable[[], object]:
    """`nview`'s Steps 2–3 on the last of 30 walk frame sets, its state as the tracker left it."""
    n_cam = len(rig.cameras)
    tracker = Tracker(rig, tuple(scene.labels), mode="nview", rate_hz=scene.rate_hz)
    mode: Any = tracker.mode
    assign_2d = mode._assign_2d
    last: list[tuple[object, object]] = []

    def keep(fr: object, tracked: object) -> object:
        last[:] = [(fr, tracked)]
        return assign_2d(fr, tracked)

    mode._assign_2d = keep
    for k in range(len(images) // n_cam):
        f = 100 + k
        t_ns = round(f / scene.rate_hz * 1e9)
        blobs = [detect_blobs(images[k * n_cam + c], cam.id, f, t_ns) for c, cam in enumerate(rig.cameras)]
        tracker.step(blobs, f, t_ns)
    fr, tracked = last[0]
    return lambda: assign_2d(fr, tracked)


# nview's kernel groups by the modules that call them (their `kernels.active()` is what a group switch turns off)
FUSION_GROUPS = {
    "frame set's blobs (`Frame.build`)": ("fusion.nview.blobs",),
    "Kalman predict + update": ("fusion.nview.filter",),
    "projection, gating, merged blobs, one-view (`mode`)": ("fusion.nview.mode",),
    "Step 4 triangulation + its summary (`views`)": ("fusion.nview.views",),
    "σ sums (`noise`)": ("fusion.nview.noise",),
    "candidates' ray pairs": ("fusion.nview.candidates",),
    "d² gates, DLT, undistortion (`mvcap.geometry`)": ("mvcap.geometry",),
}


def _fusion_groups(repeats: int) -> None:
    from bench.offline import LEVELS, _t_ns, _tracker, prepare_offline

    data = prepare_offline(LEVELS["quick"])
    off = types.SimpleNamespace(**{k: getattr(kernels, k) for k in dir(kernels) if not k.startswith("__")})
    off.active = lambda: False
    arms: dict[str, tuple[str, ...]] = {"every kernel": (), **FUSION_GROUPS}
    every = tuple(m for mods in FUSION_GROUPS.values() for m in mods)

    def run(mods: tuple[str, ...]) -> NDArray[np.int64]:
        for m in every:
            setattr(importlib.import_module(m), "kernels", off if m in mods else kernels)  # noqa: B010
        tracker, ts = _tracker(data, "nview"), []
        for blobs in data.fusion_blobs:
            f = blobs[0].frame_index
            t0 = time.perf_counter_ns()
            tracker.step(blobs, f, _t_ns(f, data.rate_hz))
            ts.append(time.perf_counter_ns() - t0)
        return np.array(ts)

    best: dict[str, NDArray[np.int64]] = {}
    for _ in range(repeats):
        for name, mods in arms.items():
            ts = run(mods)
            best[name] = np.minimum(best[name], ts) if name in best else ts
        with kernels.use("numpy"):
            ts = run(())
        best["none (NumPy reference)"] = np.minimum(best.get("none (NumPy reference)", ts), ts)
    for m in every:
        setattr(importlib.import_module(m), "kernels", kernels)  # noqa: B010
    base = best["every kernel"].mean() / 1e3
    print(f"nview from 2D, {len(data.fusion_blobs)} sets, least of {repeats} interleaved runs per set")
    print("| kernels | µs a set | sets/s | the group's share |")
    print("|---|---|---|---|")
    for name, ts in best.items():
        us = ts.mean() / 1e3
        share = "" if name == "every kernel" else f"{us - base:+.0f} µs"
        print(
            f"| {name if name in ('every kernel', 'none (NumPy reference)') else name + ' off'} | {us:.0f} | {1e6 / us:.0f} | {share} |"
        )


if __name__ == "__main__":
    main()
