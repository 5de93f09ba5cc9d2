"""`mvcap bench`: the appliance's speed figures, measured in one run and written as JSON and a markdown table.

Owns the offline measurements (mock frames pre-rendered, so rendering is excluded and reported apart:
detection, subsystems + fusion from 2D blobs, the whole path, for every fusion mode in `fusion.modes`),
the scaling sweep (synthetic markers on N-camera ring rigs straight into `fusion.tracker.Tracker`, with the
fitted cost exponent), the peers (aniposelib's `CameraGroup.triangulate` against `mvcap.geometry.RigTriangulator`
on the same 2D observations; a plain copy of the frames as the memory floor), the targets table and the
report files. Every figure is the median of repeated runs, with min and max.

NOT here: the live measurements against a real `mvcap run` subprocess (`bench.live`), putting the run together
(`bench.run`), the command line (`cli.commands.bench`). Speed is never asserted by tests; `tests/test_bench.py`
only checks that it runs.
"""

from __future__ import annotations

import cProfile
import functools
import io
import json
import math
import os
import platform
import pstats
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from mvcap.geometry import Camera, Rig, RigTriangulator, look_at, neighbour_pairs
from mvcap.messages import Blobs2D

FloatArray = NDArray[np.float64]
ImageU8 = NDArray[np.uint8]
BlobSet = list[Blobs2D]

N_CAMERAS = 8
TARGETS = {
    "offline_framesets_per_s": 500.0,
    "offline_both_cores_framesets_per_s": 1000.0,
    "fusion_only_framesets_per_s": 5000.0,
    "live_p99_ms_240": 3.0,
    "triangulation_speedup": 10.0,
    "startup_s": 3.0,
    "default_run_cpu_percent": 50.0,  # the default `mvcap run` (8 mock cameras at 120 fps), of all the cores
    "detection_ms_per_frame": 0.08,
    "overload_frame_periods": 3.0,  # p99 ≤ this many frame periods + processing (the quiet run's p50)
    "qtm_rt_added_p99_ms": 0.5,  # the QTM RT stream's p99 latency added over the WebSocket's (issue 15)
    "labelling_ms_per_set": 0.2,  # marker-set labelling + 4 rigid bodies per frame set (issue 14)
    "cluster_added_same_host_p99_ms": 0.5,  # node -> centre (issue 16)
    "cluster_added_namespaces_p99_ms": 1.0,
}


@dataclass(frozen=True)
class BenchLevel:
    """How long each part runs: `smoke` (CI, seconds), `quick` (a minute or two), `full` (≈ 25 min)."""

    name: str
    repeats: int
    offline_sets: int  # pre-rendered frame sets timed on the whole path and detection
    fusion_sets: int  # frame sets of 2D blobs timed on subsystems + fusion
    warm_sets: int  # sets a tracker is stepped through, untimed, before timing (steady state)
    scaling_sets: int
    scaling_repeats: int
    live_s: float
    live_warmup_s: float
    memory_minutes: float
    memory_sample_s: float
    peer_batch_frames: int
    peer_min_s: float  # each timed run of a peer call lasts at least this long
    replay_frames: int = 48  # frames each replay camera of the live replay runs holds in memory


LEVELS = {
    "smoke": BenchLevel("smoke", 2, 3, 10, 5, 4, 1, 1.5, 0.5, 0.02, 0.3, 5, 0.02, 8),
    # quick: a 3 s warm-up, as full: the first seconds after the first fused set load the kernels and the
    # assignment solver in the background (appliance.compose); start-up is its own row. Its 8 offline sets'
    # 64 frames fit the L3 cache; full's 30 sets (240 frames, 87 MB) are read from DRAM (detection ~40 % slower)
    "quick": BenchLevel("quick", 3, 8, 60, 20, 20, 2, 5.0, 3.0, 0.1, 0.5, 50, 0.1, 24),
    "full": BenchLevel("full", 7, 30, 240, 30, 100, 3, 60.0, 3.0, 10.0, 10.0, 100, 0.3),
}


def stat(values: Sequence[float], digits: int = 4) -> dict[str, Any]:
    """Median, min and max of repeated runs."""
    arr = np.asarray(values, dtype=np.float64)
    if arr.size == 0:
        return {"median": None, "min": None, "max": None, "runs": 0}

    def r(x: float) -> float:
        return float(f"{x:.{digits}g}")

    return {
        "median": r(float(np.median(arr))),
        "min": r(float(arr.min())),
        "max": r(float(arr.max())),
        "runs": int(arr.size),
    }


def load_average() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


# -- machine ---------------------------------------------------------------------------------------------
def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _ram_gb() -> float | None:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return round(int(line.split()[1]) / 1024**2, 1)
    except OSError:
        pass
    return None


def machine_info() -> dict[str, Any]:
    """CPU model, cores, RAM, OS, Python, numpy and OpenCV versions, and the load average now."""
    import cv2

    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "ram_gb": _ram_gb(),
        "os": platform.platform(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "opencv": cv2.__version__,
        "cv2_threads": cv2.getNumThreads(),
        "load_average": load_average(),
    }


def describe_machine(m: dict[str, Any]) -> str:
    return (
        f"{m['cpu']}, {m['cores']} cores, {m['ram_gb']} GB RAM; {m['os']}; Python {m['python']}, "
        f"numpy {m['numpy']}, OpenCV {m['opencv']}; load average {m['load_average']}"
    )


# -- offline: the paper rig, the walk scene, pre-rendered mock frames -----------------------------------------
@dataclass
class OfflineData:
    rig: Rig
    labels: tuple[str, ...]
    rate_hz: float
    marker_diameter_mm: float
    frames: list[list[ImageU8]]  # offline_sets × 8 pre-rendered images
    frame_indices: list[int]
    warm_blobs: list[BlobSet]  # the sets just before `frames`, to bring a tracker to steady state
    fusion_blobs: list[BlobSet]  # a longer run of 2D blobs (no images kept)
    render_s_per_set: list[float]


def _t_ns(frame: int, rate_hz: float) -> int:
    return round(frame / rate_hz * 1e9)


def prepare_offline(level: BenchLevel, start: int = 120) -> OfflineData:
    """Render and detect the walk scene through the 8 paper cameras (752×480, 25 markers)."""
    from drivers.mock import MockRenderer
    from mvcap import kernels

    kernels.warm_up()  # the compiled kernels loaded (or compiled) before anything is timed
    from mvcap.detection import detect_blobs
    from mvcap.presets import make_preset
    from mvcap.world import get_scene

    scene = get_scene("walk", 0)
    rig = make_preset("paper")
    renderer = MockRenderer(rig, scene, seed=0)
    for i in range(len(rig.cameras)):
        renderer.prepare(i)

    def detect_set(f: int) -> BlobSet:
        t = _t_ns(f, scene.rate_hz)
        return [detect_blobs(renderer.render(i, f), c.id, f, t) for i, c in enumerate(rig.cameras)]

    warm = [detect_set(f) for f in range(start - level.warm_sets, start)]
    frames, render_s = [], []
    indices = list(range(start, start + level.offline_sets))
    for f in indices:
        t0 = time.perf_counter()
        frames.append([renderer.render(i, f) for i in range(len(rig.cameras))])
        render_s.append(time.perf_counter() - t0)
    fusion = [detect_set(f) for f in range(start, start + level.fusion_sets)]
    return OfflineData(
        rig,
        tuple(scene.labels),
        scene.rate_hz,
        float(scene.marker_diameter_mm),
        frames,
        indices,
        warm,
        fusion,
        render_s,
    )


def _tracker(data: OfflineData, mode: str) -> Any:
    from fusion.tracker import Tracker

    tracker = Tracker(
        data.rig, data.labels, mode=mode, rate_hz=data.rate_hz, marker_diameter_mm=data.marker_diameter_mm
    )
    for blobs in data.warm_blobs:
        f = blobs[0].frame_index
        tracker.step(blobs, f, _t_ns(f, data.rate_hz))
    return tracker


def _time_detection(data: OfflineData) -> float:
    from mvcap.detection import detect_blobs

    ids = [c.id for c in data.rig.cameras]
    t0 = time.perf_counter()
    for f, images in zip(data.frame_indices, data.frames, strict=True):
        t = _t_ns(f, data.rate_hz)
        for cid, img in zip(ids, images, strict=True):
            detect_blobs(img, cid, f, t)
    return len(data.frames) / (time.perf_counter() - t0)


def _time_whole(data: OfflineData, mode: str) -> float:
    from mvcap.detection import detect_blobs

    tracker = _tracker(data, mode)
    ids = [c.id for c in data.rig.cameras]
    t0 = time.perf_counter()
    for f, images in zip(data.frame_indices, data.frames, strict=True):
        t = _t_ns(f, data.rate_hz)
        blobs = [detect_blobs(img, cid, f, t) for cid, img in zip(ids, images, strict=True)]
        tracker.step(blobs, f, t)
    return len(data.frames) / (time.perf_counter() - t0)


def _time_whole_workers(data: OfflineData, mode: str, workers: int = 2) -> float:
    """The whole path on every core: detection in `workers` processes, the frames handed over in shared
    memory (`appliance.detect_pool`), fusion in this one meanwhile (sets/s; the workers' start excluded)."""
    from appliance.detect_pool import SharedFrameDetector

    tracker = _tracker(data, mode)
    w, h = data.rig.cameras[0].image_size
    sets = [
        (f, _t_ns(f, data.rate_hz), images) for f, images in zip(data.frame_indices, data.frames, strict=True)
    ]
    with SharedFrameDetector([c.id for c in data.rig.cameras], (h, w), workers) as pool:
        for _ in pool.detect_sets(sets[: 2 * workers]):  # the workers' first sets, untimed
            pass
        t0 = time.perf_counter()
        for f, blobs in pool.detect_sets(sets):
            tracker.step(blobs, f, blobs[0].t_ns)
        return len(sets) / (time.perf_counter() - t0)


def _reference(data: OfflineData, level: BenchLevel, modes: Sequence[str]) -> dict[str, Any]:
    """Detection and fusion from 2D with the NumPy reference, each run interleaved with one on the compiled
    kernels (the load of a shared machine changes by the second): both, and the kernels' speed-up."""
    from mvcap import kernels

    def interleaved(fn: Callable[[], float]) -> dict[str, Any]:
        ref, out = [], []
        for _ in range(level.repeats):
            with kernels.use("numpy"):
                ref.append(fn())
            out.append(fn())
        return {
            "numpy": stat(ref),
            "kernels": stat(out),
            "speedup": round(float(np.median(out) / np.median(ref)), 2),
        }

    per_frame = 1e3 / len(data.rig.cameras)
    detection = interleaved(lambda: per_frame / _time_detection(data))
    detection["speedup"] = round(1.0 / detection["speedup"], 2)  # ms: lower is faster
    return {
        "detection_ms_per_frame": detection["numpy"],
        "detection_ms_per_frame_interleaved": detection,
        "subsystems_fusion_from_2d": {
            mode: interleaved(functools.partial(_fusion_rate, data, mode)) for mode in modes
        },
    }


def _fusion_rate(data: OfflineData, mode: str) -> float:
    return _time_fusion(data, mode)[0]


def _time_fusion(data: OfflineData, mode: str) -> tuple[float, float]:
    """Frame sets/s of subsystems + fusion on 2D blobs, and the share of it spent in the subsystems."""
    tracker = _tracker(data, mode)
    sub_ns = fus_ns = 0
    t0 = time.perf_counter()
    for blobs in data.fusion_blobs:
        f = blobs[0].frame_index
        tracker.step(blobs, f, _t_ns(f, data.rate_hz))
        sub_ns += tracker.last_step_ns.get("subsystems_ns", 0)
        fus_ns += tracker.last_step_ns.get("fusion_ns", 0)
    rate = len(data.fusion_blobs) / (time.perf_counter() - t0)
    return rate, sub_ns / max(sub_ns + fus_ns, 1)


def _time_copy(data: OfflineData) -> float:
    """The memory floor: one plain copy of each of the 8 frames (sets/s)."""
    t0 = time.perf_counter()
    for images in data.frames:
        for img in images:
            img.copy()
    return len(data.frames) / (time.perf_counter() - t0)


def bench_offline(data: OfflineData, level: BenchLevel, modes: Sequence[str]) -> dict[str, Any]:
    """Frame sets/s per stage and per fusion mode (median/min/max of `level.repeats` runs)."""
    detection = [_time_detection(data) for _ in range(level.repeats)]
    copies = [_time_copy(data) for _ in range(level.repeats)]
    per_mode: dict[str, Any] = {}
    for mode in modes:
        fusion = [_time_fusion(data, mode) for _ in range(level.repeats)]
        whole = [_time_whole(data, mode) for _ in range(level.repeats)]
        per_mode[mode] = {
            "whole": stat(whole),
            "whole_2_workers": stat(
                [_time_whole_workers(data, mode) for _ in range(max(level.repeats // 2, 1))]
            ),
            "detection": stat(detection),
            "subsystems_fusion_from_2d": stat([r for r, _ in fusion]),
            "subsystems_share": round(float(np.median([s for _, s in fusion])), 3),
        }
    cameras = len(data.rig.cameras)
    from mvcap import kernels

    return {
        "kernels": kernels.backend(),
        "numpy_reference": _reference(data, level, modes),
        "modes": per_mode,
        "detection": stat(detection),
        "detection_ms_per_frame": stat([1e3 / (r * cameras) for r in detection]),
        "frame_copy": stat(copies),
        "render_ms_per_set": stat([s * 1e3 for s in data.render_s_per_set]),
        "sets_whole_and_detection": len(data.frames),
        "sets_fusion": len(data.fusion_blobs),
        "cameras": len(data.rig.cameras),
        "markers": len(data.labels),
        "image_size": list(data.rig.cameras[0].image_size),
    }


def profile_fusion(data: OfflineData, mode: str, top: int = 12) -> list[dict[str, Any]]:
    """cProfile of subsystems + fusion on the 2D blobs: the functions with the most own time."""
    tracker = _tracker(data, mode)
    prof = cProfile.Profile()
    prof.enable()
    for blobs in data.fusion_blobs:
        f = blobs[0].frame_index
        tracker.step(blobs, f, _t_ns(f, data.rate_hz))
    prof.disable()
    st = pstats.Stats(prof, stream=io.StringIO())
    rows = []
    n = max(len(data.fusion_blobs), 1)
    for (file, line, func), (_, ncalls, tottime, cumtime, _) in st.stats.items():  # type: ignore[attr-defined]
        rows.append(
            {
                "function": f"{_short_path(file)}:{line}({func})",
                "calls_per_set": round(ncalls / n, 1),
                "own_us_per_set": round(tottime / n * 1e6, 1),
                "cum_us_per_set": round(cumtime / n * 1e6, 1),
            }
        )
    rows.sort(key=lambda r: -float(r["own_us_per_set"]))
    return rows[:top]


def _short_path(file: str) -> str:
    parts = Path(file).parts
    for anchor in ("site-packages", "main"):
        if anchor in parts:
            return "/".join(parts[parts.index(anchor) + 1 :])
    return file


# -- scaling: synthetic markers on N-camera ring rigs ----------------------------------------------------------
def ring_rig(n_cameras: int, radius_mm: float = 3500.0) -> Rig:
    """N cameras of 752×480 evenly on a ring around a 1.8 m volume, alternating heights, neighbour pairs."""
    from mvcap.presets import FOCAL_PX, IMAGE_SIZE_PX

    K = np.array(
        [
            [FOCAL_PX, 0.0, IMAGE_SIZE_PX[0] / 2 - 0.5],
            [0.0, FOCAL_PX, IMAGE_SIZE_PX[1] / 2 - 0.5],
            [0.0, 0.0, 1.0],
        ]
    )
    target = np.array([0.0, 0.0, 900.0])
    cams = []
    for i in range(n_cameras):
        a = 2 * math.pi * i / n_cameras
        centre = np.array([radius_mm * math.cos(a), radius_mm * math.sin(a), 2100.0 + 600.0 * (i % 2)])
        R, t = look_at(centre, target, np.array([0.0, 0.0, 1.0]))
        cams.append(Camera(f"c{i}", i, IMAGE_SIZE_PX, K, np.zeros(5), R, t))
    return Rig(tuple(cams), neighbour_pairs(n_cameras), name=f"ring{n_cameras}")


def moving_markers(n_markers: int, n_frames: int, rate_hz: float, seed: int = 0) -> FloatArray:
    """(F, M, 3) mm: markers spread in a 1.6 m cube, each swinging smoothly (≈ 0.3–1 m/s)."""
    rng = np.random.default_rng(seed)
    p0 = rng.uniform([-800.0, -800.0, 100.0], [800.0, 800.0, 1700.0], size=(n_markers, 3))
    amp = rng.uniform(50.0, 150.0, size=(n_markers, 3))
    omega = rng.uniform(2.0, 6.0, size=(n_markers, 3))
    phase = rng.uniform(0, 2 * math.pi, size=(n_markers, 3))
    t = np.arange(n_frames)[:, None, None] / rate_hz
    return np.asarray(p0 + amp * np.sin(omega * t + phase), dtype=np.float64)


def synthetic_blobs(rig: Rig, points_mm: FloatArray, rate_hz: float, noise_px: float = 0.1) -> list[BlobSet]:
    """Project (F, M, 3) points through every camera: blobs in shuffled order with pixel noise."""
    rng = np.random.default_rng(1)
    out = []
    for f, pts in enumerate(points_mm):
        t_ns = _t_ns(f, rate_hz)
        frame = []
        for cam in rig.cameras:
            uv = cam.project(pts)
            ok = cam.in_image(uv, margin_px=3.0) & (cam.depth_mm(pts) > 0)
            xy = uv[ok] + rng.normal(0.0, noise_px, size=(int(ok.sum()), 2))
            xy = xy[rng.permutation(len(xy))]
            n = len(xy)
            frame.append(
                Blobs2D(
                    cam.id,
                    f,
                    t_ns,
                    xy,
                    area_px=np.full(n, 20.0),
                    radius_px=np.full(n, 2.5),
                    roundness=np.ones(n),
                    peak=np.full(n, 220.0),
                    merged=np.zeros(n, dtype=bool),
                )
            )
        out.append(frame)
    return out


def _time_per_set_ms(
    rig: Rig, n_markers: int, level: BenchLevel, modes: Sequence[str]
) -> dict[str, list[float]]:
    """ms per frame set of a `Tracker` of each mode on the same synthetic blobs, after `warm` untimed sets; the
    modes take turns run by run (A, B, A, B), so that a change of load on the machine hits them alike."""
    from fusion.tracker import Tracker

    rate = 120.0
    warm = min(level.warm_sets, 10)
    sets = synthetic_blobs(rig, moving_markers(n_markers, warm + level.scaling_sets, rate), rate)
    labels = [f"M{i:03d}" for i in range(n_markers)]
    runs: dict[str, list[float]] = {mode: [] for mode in modes}
    for _ in range(level.scaling_repeats):
        for mode in modes:
            tracker = Tracker(rig, labels, mode=mode, rate_hz=rate)
            for f in range(warm):
                tracker.step(sets[f], f, _t_ns(f, rate))
            t0 = time.perf_counter()
            for f in range(warm, len(sets)):
                tracker.step(sets[f], f, _t_ns(f, rate))
            runs[mode].append((time.perf_counter() - t0) / level.scaling_sets * 1e3)
    return runs


def _exponent(sizes: Sequence[int], ms: Sequence[float]) -> dict[str, Any]:
    """Fitted b of time ∝ size^b over all sizes, and over the two largest (the asymptotic trend)."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.asarray(ms, float))
    b_all = float(np.polyfit(x, y, 1)[0])
    b_last = float((y[-1] - y[-2]) / (x[-1] - x[-2]))
    verdict = (
        "linear or better"
        if b_last <= 1.25
        else ("between linear and quadratic" if b_last < 1.8 else "quadratic or worse")
    )
    return {"exponent_fit": round(b_all, 2), "exponent_largest": round(b_last, 2), "growth": verdict}


SCALING_MODES = ("nview", "paper")  # the default fusion mode, and the paper's as published
SCALING_MARKERS = (25, 100, 200)  # on 8 cameras
SCALING_CAMERAS = (8, 16, 32)  # with 25 markers


def bench_scaling(level: BenchLevel, modes: Sequence[str] = SCALING_MODES) -> dict[str, Any]:
    """Time per frame set of each mode for 25/100/200 markers (8 cameras) and 8/16/32 cameras (25 markers), and
    the fitted growth exponents: {"unit", "markers", "cameras", "modes": {mode: {"markers_8_cameras",
    "cameras_25_markers" (size → stat), "markers_fit", "cameras_fit"}}}."""
    by_markers = {m: _time_per_set_ms(ring_rig(8), m, level, modes) for m in SCALING_MARKERS}
    by_cameras = {c: _time_per_set_ms(ring_rig(c), 25, level, modes) for c in SCALING_CAMERAS}
    per_mode: dict[str, dict[str, Any]] = {}
    for mode in modes:
        mk = {str(k): stat(v[mode]) for k, v in by_markers.items()}
        cm = {str(k): stat(v[mode]) for k, v in by_cameras.items()}
        per_mode[mode] = {
            "markers_8_cameras": mk,
            "cameras_25_markers": cm,
            "markers_fit": _exponent(SCALING_MARKERS, [mk[str(m)]["median"] for m in SCALING_MARKERS]),
            "cameras_fit": _exponent(SCALING_CAMERAS, [cm[str(c)]["median"] for c in SCALING_CAMERAS]),
        }
    return {
        "unit": "ms per frame set",
        "markers": list(SCALING_MARKERS),
        "cameras": list(SCALING_CAMERAS),
        "modes": per_mode,
    }


# -- peers -------------------------------------------------------------------------------------------------
def distorted_paper_rig() -> Rig:
    """The paper rig with a mild barrel distortion, so that both triangulations must undistort."""
    from mvcap.presets import make_preset

    rig = make_preset("paper")
    dist = np.array([-0.08, 0.02, 0.0, 0.0, 0.0])
    return rig.with_cameras([Camera(c.name, c.id, c.image_size, c.K, dist, c.R, c.t_mm) for c in rig.cameras])


def peer_observations(rig: Rig, n_frames: int, noise_px: float = 0.3) -> tuple[FloatArray, FloatArray]:
    """Truth (N, 3) mm from the walk scene and its (C, N, 2) distorted pixels + noise, NaN where unseen."""
    from mvcap.world import get_scene

    scene = get_scene("walk", 0)
    pts = scene.positions_mm[100 : 100 + n_frames].reshape(-1, 3)
    pts = pts[np.all(np.isfinite(pts), axis=1)]
    rng = np.random.default_rng(2)
    uv = np.full((len(rig.cameras), len(pts), 2), np.nan)
    for i, cam in enumerate(rig.cameras):
        proj = cam.project(pts)
        ok = cam.in_image(proj) & (cam.depth_mm(pts) > 0)
        uv[i, ok] = proj[ok] + rng.normal(0.0, noise_px, size=(int(ok.sum()), 2))
    return np.asarray(pts, dtype=np.float64), uv


def mvcap_triangulate(tri: RigTriangulator, uv: FloatArray, refine: bool = True) -> FloatArray:
    """The timed mvcap call, the same work as aniposelib's `CameraGroup.triangulate(uv)`: (C, N, 2) distorted
    pixels (NaN = unseen) → (N, 3) mm by one vectorised Newton undistortion of every camera's pixels, the
    conditioned DLT and, with `refine`, one Gauss–Newton step on the reprojection error.

    `tri` holds the per-rig constants (conditioning, the DLT's per-view row products, distortion terms), built
    once outside the timed call, as a tracker holds them and as aniposelib's `CameraGroup` is built once."""
    return tri.triangulate(uv, refine=refine)


def _errors_mm(truth: FloatArray, est: FloatArray, seen2: NDArray[np.bool_]) -> dict[str, Any]:
    e = np.linalg.norm(est[seen2] - truth[seen2], axis=1)
    e = e[np.isfinite(e)]
    if e.size == 0:
        return {"points": 0}
    return {
        "points": int(e.size),
        "mean_mm": round(float(e.mean()), 4),
        "median_mm": round(float(np.median(e)), 4),
        "max_mm": round(float(e.max()), 3),
        "nan": int(np.count_nonzero(~np.isfinite(est[seen2, 0]))),
    }


def _time_run(fn: Callable[[], object], min_s: float) -> float:
    """Mean µs per call over as many calls as fit in `min_s`."""
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= min_s:
            return dt / n * 1e6


def _time_interleaved(
    fns: dict[str, Callable[[], object]], repeats: int, min_s: float
) -> dict[str, list[float]]:
    """Per-call µs of several functions, `repeats` runs each (`_time_run`), interleaved (A, B, A, B, ...), so
    that a change of the machine's load during the measurement affects them alike."""
    for fn in fns.values():
        fn()  # warm-up (JIT, caches)
    out: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            out[name].append(_time_run(fn, min_s))
    return out


def _aniposelib_group(rig: Rig) -> Any:
    from aniposelib.cameras import Camera as ACamera
    from aniposelib.cameras import CameraGroup

    cams = [
        ACamera(name=c.name, size=c.image_size, matrix=c.K, dist=c.dist, rvec=c.rvec, tvec=c.t_mm)
        for c in rig.cameras
    ]
    return CameraGroup(cams)


def bench_triangulation(level: BenchLevel) -> dict[str, Any]:
    """aniposelib `CameraGroup.triangulate` vs mvcap's `RigTriangulator` (Newton undistortion + DLT + one
    Gauss–Newton step; also without the step), same observations, the runs interleaved."""
    rig = distorted_paper_rig()
    out: dict[str, Any] = {"rig": "paper preset, 8 cameras, k1=-0.08 k2=0.02", "noise_px": 0.3}
    RigTriangulator(rig.cameras)  # the first build also pays numpy's one-off lazy initialisation
    t0 = time.perf_counter()
    tri = RigTriangulator(rig.cameras)
    out["mvcap_build_us"] = round((time.perf_counter() - t0) * 1e6, 1)  # once per rig, not in the timed call
    try:
        group = _aniposelib_group(rig)
        import aniposelib

        out["aniposelib_version"] = getattr(aniposelib, "__version__", "?")
    except Exception as err:  # a missing or broken optional peer is reported, never fatal
        out["skipped"] = f"peer skipped: {type(err).__name__}: {err}"
        group = None
    repeats = max(level.repeats, 3)
    for name, frames in (("one_frame_set", 1), ("batch", level.peer_batch_frames)):
        truth, uv = peer_observations(rig, frames)
        seen2 = np.isfinite(uv[..., 0]).sum(axis=0) >= 2
        case: dict[str, Any] = {"points": len(truth), "points_seen_by_2": int(seen2.sum())}
        fns: dict[str, Callable[[], object]] = {
            "mvcap": partial(mvcap_triangulate, tri, uv),
            "mvcap_dlt": partial(mvcap_triangulate, tri, uv, refine=False),
        }
        case["mvcap_error"] = _errors_mm(truth, mvcap_triangulate(tri, uv), seen2)
        case["mvcap_dlt_error"] = _errors_mm(truth, mvcap_triangulate(tri, uv, refine=False), seen2)
        if group is not None:
            try:
                case["aniposelib_error"] = _errors_mm(truth, np.asarray(group.triangulate(uv)), seen2)
                case["aniposelib_fast_error"] = _errors_mm(
                    truth, np.asarray(group.triangulate(uv, fast=True)), seen2
                )
                fns["aniposelib"] = partial(group.triangulate, uv)
                fns["aniposelib_fast"] = partial(group.triangulate, uv, fast=True)
            except Exception as err:  # the peer failing at run time is a result, not a crash
                case["skipped"] = f"peer skipped: {type(err).__name__}: {err}"
        try:
            times = _time_interleaved(fns, repeats, level.peer_min_s)
        except Exception as err:  # as above, a peer failing while timed
            case["skipped"] = f"peer skipped: {type(err).__name__}: {err}"
            times = _time_interleaved({k: fns[k] for k in ("mvcap", "mvcap_dlt")}, repeats, level.peer_min_s)
        for key, values in times.items():
            case[f"{key}_us"] = stat(values)
        if "aniposelib_us" in case:
            ani_us = case["aniposelib_us"]["median"]
            case["speedup"] = round(ani_us / case["mvcap_us"]["median"], 1)
            case["speedup_dlt"] = round(ani_us / case["mvcap_dlt_us"]["median"], 1)
        out[name] = case
    return out


def bench_peers(offline: dict[str, Any], level: BenchLevel) -> dict[str, Any]:
    """(a) aniposelib triangulation, (b) the memory floor, (c) the paper mode against later modes."""
    det = offline["detection"]["median"]
    cp = offline["frame_copy"]["median"]
    modes = offline["modes"]
    paper = modes.get("paper", {}).get("subsystems_fusion_from_2d", {}).get("median")
    compare = {
        m: {
            "fusion_from_2d_sets_per_s": v["subsystems_fusion_from_2d"]["median"],
            "whole_sets_per_s": v["whole"]["median"],
            "relative_to_paper": round(v["subsystems_fusion_from_2d"]["median"] / paper, 2)
            if paper
            else None,
        }
        for m, v in modes.items()
    }
    return {
        "aniposelib": bench_triangulation(level),
        "memory_floor": {
            "frame_copy_sets_per_s": cp,
            "detection_sets_per_s": det,
            "copy_us_per_set": round(1e6 / cp, 1),
            "detection_us_per_set": round(1e6 / det, 1),
            "detection_over_copy": round(cp / det, 1),
        },
        "modes": compare,
    }


# -- targets and report --------------------------------------------------------------------------------------
def _fmt(s: dict[str, Any] | None, unit: str = "") -> str:
    if not s or s.get("median") is None:
        return "n/a"
    return f"{s['median']:.4g}{unit} ({s['min']:.4g}–{s['max']:.4g})"


def _miss(measured: float, target: float, higher_better: bool) -> str:
    if higher_better:
        return (
            "met"
            if measured >= target
            else f"missed: {measured / target:.0%} of target ({target / measured:.1f}× short)"
        )
    return "met" if measured <= target else f"missed: {measured / target:.1f}× the limit"


def targets(result: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per target: figure, target, measured, met/missed (by how much) and what bounds it."""
    rows: list[dict[str, Any]] = []
    off = result["offline"]
    for mode, v in off["modes"].items():
        whole = v["whole"]["median"]
        det = v["detection"]["median"]
        fus = v["subsystems_fusion_from_2d"]["median"]
        rows.append(
            {
                "figure": f"offline whole path, mode {mode} (sets/s)",
                "target": f"≥ {TARGETS['offline_framesets_per_s']:.0f}",
                "measured": _fmt(v["whole"]),
                "verdict": _miss(whole, TARGETS["offline_framesets_per_s"], True),
                "bound": f"detection alone {1e3 / det:.2f} ms/set, subsystems+fusion {1e3 / fus:.2f} ms/set, in "
                "one thread: a second detection thread in the same process measured 0.83–0.93× the rate (GIL "
                "hand-offs cost more than the GIL-free OpenCV work gains)",
            }
        )
        if "whole_2_workers" in v:
            two = v["whole_2_workers"]["median"]
            rows.append(
                {
                    "figure": f"offline whole path, both cores, mode {mode} (sets/s)",
                    "target": f"≥ {TARGETS['offline_both_cores_framesets_per_s']:.0f}",
                    "measured": _fmt(v["whole_2_workers"]),
                    "verdict": _miss(two, TARGETS["offline_both_cores_framesets_per_s"], True),
                    "bound": f"detection in 2 worker processes (frames in shared memory), fusion "
                    f"{1e3 / fus:.2f} ms/set in the main process meanwhile: the slower of the two bounds it, "
                    "with the 2 cores shared by 3 processes",
                }
            )
        rows.append(
            {
                "figure": f"subsystems + fusion from 2D, mode {mode} (sets/s)",
                "target": f"≥ {TARGETS['fusion_only_framesets_per_s']:.0f}",
                "measured": _fmt(v["subsystems_fusion_from_2d"]),
                "verdict": _miss(fus, TARGETS["fusion_only_framesets_per_s"], True),
                "bound": f"{v['subsystems_share']:.0%} before the fusion centre (undistortion"
                f"{'' if mode == 'nview' else ' and the 4 subsystems'}); the rest is Python calling numpy a few "
                "hundred times per set at 1–3 µs a call on arrays of 25–3,000 elements (profile below): closing "
                "the gap needs a compiled kernel for the assignment, triangulation and filter",
            }
        )
    rows.extend(_live_rows(result))
    rows.extend(qtm_rt_rows(result))
    rows.extend(_cluster_rows(result))
    rows.extend(_labelling_rows(result))
    rows.extend(_peer_rows(result))
    mem = result.get("memory") or {}
    if mem.get("samples"):
        rows.append(
            {
                "figure": f"RSS over {mem['minutes']:g} min live at {mem['fps']:g} fps",
                "target": "flat",
                "measured": f"{mem['rss_start_mb']:.1f} → {mem['rss_end_mb']:.1f} MB, "
                f"slope {mem['slope_mb_per_min']:+.3f} MB/min after warm-up",
                "verdict": "met" if mem["flat"] else "missed: RSS grows",
                "bound": mem.get("criterion", ""),
            }
        )
    return rows


def live_label(key: str, v: dict[str, Any]) -> str:
    """How a live run is named in the report: `120` → "live 120 fps (8 mock cameras rendering)",
    `replay_240_16cam` → "live replay 240 fps, 16 cameras"."""
    if key.startswith("replay_"):
        qtm = " + a qtm-rt client and its paired WebSocket client" if v.get("qtm_rt") else ""
        return f"live replay {v.get('fps', 240):g} fps, {v.get('cameras', '?')} cameras{qtm}"
    return (
        f"live {key} fps ({v.get('cameras', 8)} mock cameras rendering)"
        if key[:1].isdigit()
        else f"live {key}"
    )


def _cpu_bound(v: dict[str, Any], cores: int, what: str) -> str:
    node, main = float(v.get("node_cpu_percent", float("nan"))), float(v["server_cpu_percent"])
    busy = (
        f" = {node + main:.0f} % of the {cores} cores' {100 * cores} %: at each frame burst the processes "
        "wait for a core, the fusion queue fills and drops sets"
        if node + main >= 75 * cores
        else ""
    )
    return f"CPU: capture nodes ({what}) {node:.0f} % of a core in all, main process (fusion, web) {main:.0f} %{busy}"


def _named_bottleneck(v: dict[str, Any]) -> str:
    """The stage the appliance's status named the bottleneck at the end of the window, if it named one."""
    b = v.get("status_bottleneck") or {}
    if not b.get("stage"):
        return ""
    return f"; the status names {b['stage']} ({b.get('reason', '')})"


def _live_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    cores = int((result.get("machine") or {}).get("cores") or 1)
    for key, v in (result.get("live") or {}).items():
        label = live_label(key, v)
        if "error" in v:
            rows.append(
                {"figure": label, "target": "", "measured": "n/a", "verdict": v["error"], "bound": ""}
            )
            continue
        lat = v["latency_ms"]["set_complete_to_sent"]
        fps = float(v.get("fps", key if key[:1].isdigit() else 240))
        target = TARGETS["live_p99_ms_240"] if fps == 240.0 and not v.get("qtm_rt") else None
        replay = v.get("source") == "replay"
        what = (
            f"{v.get('cameras', 8)} replay cameras serving frames from memory + detection"
            if replay
            else f"{v.get('cameras', 8)} mock cameras rendering + detection"
        )
        verdict = _miss(lat["p99"], target, False) if target else "—"
        if replay and target and v["dropped"] > 0:
            verdict += f"; {v['dropped']} sets dropped (target 0)"
        rows.append(
            {
                "figure": f"{label}: frame set complete → WebSocket sent, p99 (ms)",
                "target": (f"≤ {target:g}" + (", 0 dropped" if replay else "")) if target else "(report)",
                "measured": f"p50 {lat['p50']:.3g}, p99 {lat['p99']:.3g}, p99.9 {lat['p999']:.3g}, max {lat['max']:.3g}",
                "verdict": verdict,
                "bound": f"fused {v.get('fused_per_s', 0.0):.0f} of {fps:g} sets/s, {v['dropped']} sets dropped; "
                + _cpu_bound(v, cores, what)
                + _named_bottleneck(v),
            }
        )
    rows.extend(_overload_rows(result))
    return rows


def qtm_rt_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """A row per live run that had a `qtm-rt` client beside the WebSocket one (`bench.live.QtmClient`)."""
    rows = []
    for key, v in (result.get("live") or {}).items():
        q = v.get("qtm_rt") if isinstance(v, dict) else None
        if not q:
            continue
        label = live_label(key, v)
        if "error" in q:
            rows.append({"figure": f"{label}: QTM RT", "target": "", "measured": "n/a", "verdict": q["error"],
                         "bound": ""})  # fmt: skip
            continue
        lat, ws, added = (
            q["set_complete_to_qtm_received"],
            q["set_complete_to_ws_received"],
            q["added_over_ws_ms"],
        )
        sep = q.get("added_over_separate_ws_ms") or added
        target = TARGETS["qtm_rt_added_p99_ms"]
        verdict = _miss(added["p99"], target, False)
        cpu = q.get("server_pack_write_cpu_us") or {}
        cpu_text = (
            f"; the server packs and writes a frame in p50 {cpu['p50']:.0f}, p99 {cpu['p99']:.0f} µs CPU"
            if cpu
            else ""
        )
        if q["missing_vs_ws"]:
            verdict += f"; {q['missing_vs_ws']} frames the WebSocket had were missing (target 0)"
        rows.append(
            {
                "figure": f"{label}: QTM RT (qtm-rt 3.1.0, 3D + 6D): frame set complete → client received (ms); "
                "added over the WebSocket, p99",
                "target": f"added ≤ {target:g}, 0 missing",
                "measured": f"p50 {lat['p50']:.3g}, p99 {lat['p99']:.3g} (WebSocket client p50 {ws['p50']:.3g}, "
                f"p99 {ws['p99']:.3g}); added p50 {added['p50']:.3g}, p99 {added['p99']:.3g} (against the "
                f"WebSocket client of another process: p99 {sep['p99']:.3g}){cpu_text}",
                "verdict": verdict,
                "bound": f"{q['frames_compared']} frames compared, {q['missing_vs_ws']} missing, "
                f"{q['extra_vs_ws']} extra; added = {q.get('added_definition', 'qtm-rt − WebSocket receipt')} "
                "(a wait for a core delays both receipts alike); the server writes each QTM frame in the bus's "
                "fan-out, before the WebSocket sender is woken",
            }
        )
    return rows


def _cluster_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """The node -> centre added latency of `bench.cluster` (issue 16), same host and across namespaces."""
    c = result.get("cluster") or {}
    rows = []
    for key, where, target in (
        ("p99_added_same_host_ms", "same host", TARGETS["cluster_added_same_host_p99_ms"]),
        ("p99_added_namespaces_ms", "across network namespaces", TARGETS["cluster_added_namespaces_p99_ms"]),
    ):
        v = c.get(key)
        if v is None:
            continue
        rows.append(
            {
                "figure": f"cluster, node → centre added latency, {where}, p99 (ms)",
                "target": f"≤ {target:g}",
                "measured": f"{v:.3g}",
                "verdict": _miss(float(v), target, False),
                "bound": f"{c.get('nodes', '?')} nodes, {c.get('cameras', '?')} cameras over Zenoh: the node's "
                "publish time to the frames sitting in their sets at the centre; Python's per-message decoding "
                "and assembly at the centre (docs/deployment.md)",
            }
        )
    return rows


def _labelling_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    """Labelling + rigid bodies per frame set (`bench.labelling`, issue 14)."""
    v = result.get("labelling") or {}
    if "ms_per_set" not in v:
        return []
    target = TARGETS["labelling_ms_per_set"]
    return [
        {
            "figure": "labelling (41-marker subject) + 4 rigid bodies per frame set (CPU ms)",
            "target": f"≤ {target:g}",
            "measured": f"{v['ms_per_set']:.3g} (labelling {v['labelling_ms_per_set']:.3g}, bodies "
            f"{v['bodies_ms_per_set']:.3g}); labels {v['labels_correct']:.2%} correct, {v['labels_wrong']:.2%} wrong",
            "verdict": _miss(float(v["ms_per_set"]), target, False),
            "bound": "the rigid bodies are one compiled call per usual frame set (kernels.rigid_track); the "
            "labeller is still many small NumPy calls and dict look-ups per set, with its seeding search in the "
            "first second in view and a scale update every 10th set",
        }
    ]


def _overload_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    rows = []
    ov = result.get("overload") or {}
    quiet = (result.get("live") or {}).get("replay_240_8cam") or {}
    processing = float(quiet.get("p50_ms") or 0.0)
    for run in (ov, ov.get("as_unit") or {}):
        if not run:
            continue
        limit = TARGETS["overload_frame_periods"] * float(run["frame_period_ms"]) + processing
        nice = int(run.get("nice", 0))
        how = f", the appliance at the systemd unit's Nice={nice}" if nice else ", `mvcap run` at niceness 0"
        rows.append(
            {
                "figure": f"overload: live replay 240 fps, 8 cameras, {run.get('hogs', 2)} busy-loop processes "
                f"saturating the cores{how}: fused sets' latency p99 (ms)",
                "target": f"≤ 3 frame periods + processing = {limit:.3g}",
                "measured": "n/a" if "error" in run else f"p50 {run['p50_ms']:.3g}, p99 {run['p99_ms']:.3g}",
                "verdict": run["error"] if "error" in run else _miss(run["p99_ms"], limit, False),
                "bound": "n/a"
                if "error" in run
                else f"fused {run['fused_per_s']:.0f} of 240 sets/s, {run['dropped']} dropped from the fusion queue "
                f"and {run.get('stale', 0)} too old when their turn came (the queue holds 2 sets; a set grabbed more "
                "than 3 frame periods before fusion starts is dropped unfused), so what remains is serialising and "
                "sending with the cores shared with the hogs (processing = the quiet run's p50)"
                + _named_bottleneck(run.get("run") or {}),
            }
        )
    startup = result.get("startup_s")
    if "startup_s" in result:
        rows.append(
            {
                "figure": "start-up: `mvcap run` (8 mock cameras, 120 fps) started → first fused frame set (s)",
                "target": f"≤ {TARGETS['startup_s']:g}",
                "measured": "n/a" if startup is None else f"{startup:.3g}",
                "verdict": "no fused frame (see live 120)"
                if startup is None
                else _miss(startup, TARGETS["startup_s"], False),
                "bound": "the capture node's fork server importing numpy and OpenCV and loading the cached kernels, "
                "then each mock camera's truth and blob stamps before its first frame (scipy and the main "
                "process's kernels load after the first fused set)",
            }
        )
    cpu = result.get("default_run_cpu_percent")
    if cpu:
        rows.append(
            {
                "figure": "CPU of the default `mvcap run` (8 mock cameras rendering at 120 fps, one WebSocket "
                "client), share of all the cores (%)",
                "target": f"≤ {TARGETS['default_run_cpu_percent']:g}",
                "measured": f"{cpu['machine_percent']:.1f} (the status said {cpu['status_machine_percent']:.1f})",
                "verdict": _miss(cpu["machine_percent"], TARGETS["default_run_cpu_percent"], False),
                "bound": f"capture nodes {cpu['nodes_percent_of_a_core']:.0f} % of a core (rendering, stamps, "
                f"detection), main process {cpu['process_percent_of_a_core']:.0f} % (fusion, web), over "
                f"{cpu['cores']} cores; `GET /status` shows it as `cpu`",
            }
        )
    det = result.get("detection_ms_per_frame") or {}
    if det.get("median") is not None:
        rows.append(
            {
                "figure": "detection, one 752×480 frame, one core (ms)",
                "target": f"≤ {TARGETS['detection_ms_per_frame']:g}",
                "measured": _fmt(det),
                "verdict": _miss(det["median"], TARGETS["detection_ms_per_frame"], False),
                "bound": f"kernels: {result.get('offline', {}).get('kernels', '?')}; one compiled pass per frame "
                "(threshold, components, moments), then Python building the blobs and the reference's slow path "
                "for crowded and merged blobs (NumPy reference: "
                f"{_fmt((result.get('offline', {}).get('numpy_reference') or {}).get('detection_ms_per_frame'))}"
                " ms); reading the frame from memory takes about 0.03 ms (the memory floor under Peers)",
            }
        )
    return rows


def _peer_rows(result: dict[str, Any]) -> list[dict[str, Any]]:
    ani = (result.get("peers") or {}).get("aniposelib") or {}
    rows = []
    for case in ("one_frame_set", "batch"):
        c = ani.get(case)
        if not c:
            continue
        if "speedup" not in c:
            rows.append(
                {
                    "figure": f"triangulation vs aniposelib ({case})",
                    "target": "≥ 10×, error ≤",
                    "measured": f"mvcap {_fmt(c['mvcap_us'], ' µs')}",
                    "verdict": ani.get("skipped") or c.get("skipped", "peer skipped"),
                    "bound": "",
                }
            )
            continue
        e_m, e_a = c["mvcap_error"].get("mean_mm", math.nan), c["aniposelib_error"].get("mean_mm", math.nan)
        fast_enough = c["speedup"] >= TARGETS["triangulation_speedup"]
        accurate = e_m <= e_a * 1.01  # equal within 1 %
        if fast_enough and accurate:
            verdict = "met"
        elif fast_enough:
            verdict = f"missed: error {e_m / e_a:.2f}× aniposelib's"
        else:
            verdict = _miss(c["speedup"], TARGETS["triangulation_speedup"], True)
            verdict += "" if accurate else f"; error {e_m / e_a:.2f}× aniposelib's"
        rows.append(
            {
                "figure": f"triangulation vs aniposelib, {c['points']} points ({case})",
                "target": "≥ 10× faster, error ≤",
                "measured": f"{c['speedup']:g}× ({c['mvcap_us']['median']:.4g} vs {c['aniposelib_us']['median']:.4g} µs); "
                f"mean error {e_m:.3f} vs {e_a:.3f} mm",
                "verdict": verdict,
                "bound": "mvcap: per-rig constants (conditioning, the DLT's per-view row products, distortion "
                "terms) built once outside the timed call, as a tracker holds them and as aniposelib's CameraGroup "
                "is built once; per call a vectorised Newton undistortion of all C×N pixels, every point's DLT "
                "normal equations as one (10, 5C) @ (5C, N) product, closed-form 3×3 solves and one Gauss–Newton "
                f"step (DLT alone {c['mvcap_dlt_us']['median']:.4g} µs): about 100 numpy calls, so their "
                "per-call overhead bounds it at 25 points and passes over the C×N arrays at 2500; aniposelib: cv2 "
                "undistortion per camera + JAX-vmapped SVD, dispatch per call",
            }
        )
    return rows


def _md_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return lines


def render_markdown(result: dict[str, Any]) -> str:
    m = result["machine"]
    lines = [
        "# mvcap bench",
        "",
        f"Command: `{result['command']}` (level `{result['level']}`), {result['started']}.",
        "",
        f"Machine: {describe_machine(m)}. Load average at the end: {result['load_average_end']}.",
        "",
        "Each figure: median of repeated runs (min–max).",
        "",
        "## Targets",
        "",
    ]
    lines += _md_table(
        ["figure", "target", "measured", "verdict", "what bounds it"],
        [[r["figure"], r["target"], r["measured"], r["verdict"], r["bound"]] for r in result["targets"]],
    )
    lines += ["", *_offline_md(result["offline"]), "", *_live_md(result), "", *_scaling_md(result["scaling"])]
    lines += ["", *_peers_md(result["peers"]), ""]
    prof = result.get("profile_fusion") or []
    if prof:
        lines += [
            f"## Where subsystems + fusion spend their time (cProfile, mode {result.get('profile_mode', 'paper')}, own time)",
            "",
        ]
        lines += _md_table(
            ["function", "calls/set", "own µs/set", "cum µs/set"],
            [[p["function"], p["calls_per_set"], p["own_us_per_set"], p["cum_us_per_set"]] for p in prof],
        )
        lines.append("")
    return "\n".join(lines)


def _offline_md(off: dict[str, Any]) -> list[str]:
    lines = [
        f"## Offline, one process ({off['cameras']} mock cameras {off['image_size'][0]}×{off['image_size'][1]}, "
        f"{off['markers']} markers; frames pre-rendered)",
        "",
    ]
    rows = [
        [
            mode,
            _fmt(v["whole"]),
            _fmt(v["detection"]),
            _fmt(v["subsystems_fusion_from_2d"]),
            f"{v['subsystems_share']:.0%}",
        ]
        for mode, v in off["modes"].items()
    ]
    lines += _md_table(
        [
            "mode",
            "whole path sets/s",
            "detection sets/s",
            "subsystems+fusion from 2D sets/s",
            "share in subsystems",
        ],
        rows,
    )
    lines += ["", f"Rendering (excluded above): {_fmt(off['render_ms_per_set'], ' ms')} per set of 8 frames."]
    return lines


def _live_md(result: dict[str, Any]) -> list[str]:
    lines = [
        "## Live (`mvcap run` subprocess: mock cameras rendering, or replay cameras serving frames from memory; "
        "WebSocket client on /api/v1/live)",
        "",
    ]
    rows = []
    runs = dict((result.get("live") or {}).items())
    ov = result.get("overload") or {}
    if "run" in ov:
        runs["overload"] = {**ov["run"], "cameras": 8}
    for key, v in runs.items():
        label = (
            live_label(key, v) if key != "overload" else f"overload ({ov.get('hogs', 2)} busy-loop processes)"
        )
        if "error" in v:
            rows.append([label, v["error"], "", "", "", "", "", "", ""])  # one cell per column
            continue
        lat = v["latency_ms"]
        c, e, r = lat["set_complete_to_sent"], lat["exposure_to_sent"], lat["sent_to_received"]
        rows.append(
            [
                label,
                f"{c['p50']:.3g} / {c['p99']:.3g} / {c['p999']:.3g} / {c['max']:.3g}",
                f"{e['p50']:.3g} / {e['p99']:.3g}",
                f"{r['p50']:.3g} / {r['p99']:.3g}",
                f"{v['fused_per_s']:.1f}",
                f"{v['dropped']} ({v['dropped_percent']:.1f} %)",
                f"{v['server_cpu_percent']:.0f} % / {v.get('node_cpu_percent', float('nan')):.0f} %",
                f"{v['rss_start_mb']:.0f} → {v['rss_end_mb']:.0f}",
                f"{v['seconds']:g}",
            ]
        )
    lines += _md_table(
        [
            "run",
            "set complete → sent ms p50/p99/p99.9/max",
            "exposure → sent p50/p99",
            "sent → client p50/p99",
            "fused sets/s",
            "dropped sets",
            "CPU main / capture node (1 core = 100 %)",
            "RSS MB",
            "s",
        ],
        rows,
    )
    mem = result.get("memory") or {}
    if mem.get("samples"):
        lines += [
            "",
            f"Memory: {mem['minutes']:g} min at {mem['fps']:g} fps with a client attached, {mem['samples']} RSS samples: "
            f"{mem['rss_start_mb']:.1f} → {mem['rss_end_mb']:.1f} MB (max {mem['rss_max_mb']:.1f}), slope "
            f"{mem['slope_mb_per_min']:+.3f} MB/min after warm-up — {'flat' if mem['flat'] else 'GROWS'} ({mem['criterion']}).",
        ]
    return lines


def _scaling_md(sc: dict[str, Any]) -> list[str]:
    modes = list(sc["modes"])
    lines = [
        f"## Scaling (synthetic ring rigs straight into the tracker, {sc['unit']}, modes {', '.join(modes)})",
        "",
    ]
    per = [sc["modes"][m] for m in modes]
    rows = [
        [f"{k} markers, 8 cameras", *(_fmt(v["markers_8_cameras"][k], " ms") for v in per)]
        for k in per[0]["markers_8_cameras"]
    ]
    rows += [
        [f"{k} cameras, 25 markers", *(_fmt(v["cameras_25_markers"][k], " ms") for v in per)]
        for k in per[0]["cameras_25_markers"]
    ]
    for what, key, last in (("markers", "markers_fit", "100→200"), ("cameras", "cameras_fit", "16→32")):
        fits = [v[key] for v in per]
        rows.append(
            [
                f"cost ∝ {what}^b: b fitted ({last})",
                *(f"{f['exponent_fit']} ({f['exponent_largest']}): {f['growth']}" for f in fits),
            ]
        )
    lines += _md_table(["case", *(f"mode {m}" for m in modes)], rows)
    return lines


def _peers_md(peers: dict[str, Any]) -> list[str]:
    lines = ["## Peers", ""]
    ani = peers["aniposelib"]
    if "skipped" in ani:
        lines.append(f"aniposelib: {ani['skipped']}")
    rows = []
    for case in ("one_frame_set", "batch"):
        c = ani.get(case)
        if not c:
            continue
        for key, label in (
            ("mvcap", "mvcap RigTriangulator: Newton undistortion + DLT + 1 Gauss–Newton step"),
            ("mvcap_dlt", "mvcap RigTriangulator(refine=False): Newton undistortion + DLT"),
            ("aniposelib", "aniposelib triangulate (JAX DLT)"),
            ("aniposelib_fast", "aniposelib triangulate(fast=True)"),
        ):
            if f"{key}_us" in c:
                err = c[f"{key}_error"]
                rows.append(
                    [
                        case,
                        c["points"],
                        label,
                        _fmt(c[f"{key}_us"], " µs"),
                        err.get("mean_mm"),
                        err.get("max_mm"),
                    ]
                )
    lines += _md_table(["case", "points", "method", "time per call", "mean error mm", "max error mm"], rows)
    mf = peers["memory_floor"]
    lines += [
        "",
        f"Memory floor: a plain copy of the 8 frames takes {mf['copy_us_per_set']} µs per set; mvcap's detection "
        f"{mf['detection_us_per_set']} µs ({mf['detection_over_copy']}× the copy).",
        "",
    ]
    lines += _md_table(
        ["fusion mode", "from 2D sets/s", "whole path sets/s", "relative to paper"],
        [
            [m, v["fusion_from_2d_sets_per_s"], v["whole_sets_per_s"], v["relative_to_paper"]]
            for m, v in peers["modes"].items()
        ],
    )
    lines += ["", "Accuracy of the modes: docs/fusion-modes.md."]
    return lines


def write_reports(result: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    j, md = out_dir / "bench.json", out_dir / "bench.md"
    j.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    md.write_text(render_markdown(result), encoding="utf-8")
    return j, md


def level_dict(level: BenchLevel) -> dict[str, Any]:
    return asdict(level)
