"""The compiled kernels (`mvcap.kernels`, numba) give what their NumPy references give.

Same blobs (centroids, areas, shapes) from mock, crowded and real frames; the same undistorted points and
triangulated positions (within 1e-6 mm) on a real rig; the same α-β filter states; and whole takes tracked
with the same IDs and positions within 1e-6 mm, by both fusion modes, on mock and on real 2D data.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, TypeVar

import cv2
import numpy as np
import pytest

from appliance.offline import load_rig_auto_pairs, npz_frames
from drivers.mock import _STAMP_BANKS, SUBPIXEL, MockRenderer, _draw, _stamp_indices
from fusion.filter import AlphaBetaFilter, FilterConfig
from fusion.tracker import Tracker
from mvcap import kernels
from mvcap.detection import DetectionConfig, FrameSetDetector, detect_blobs
from mvcap.errors import ConfigError
from mvcap.geometry import Camera, RigTriangulator, Triangulator, Undistorter
from mvcap.messages import Blobs2D, FusedFrame
from mvcap.presets import make_preset
from mvcap.world import get_scene

pytestmark = pytest.mark.skipif(kernels.backend() != "numba", reason="numba backend not available")

DATA = Path(__file__).parent / "data"
BTS = DATA / "bts_gait9"
T = TypeVar("T")


@pytest.fixture(scope="module", autouse=True)
def _warm() -> None:
    kernels.warm_up()


def both(fn: Callable[[], T]) -> tuple[T, T]:
    """fn() with the NumPy reference, then with the compiled kernels."""
    with kernels.use("numpy"):
        ref = fn()
    with kernels.use("numba"):
        out = fn()
    return ref, out


def assert_same_blobs(ref: Blobs2D, out: Blobs2D) -> None:
    assert len(ref) == len(out)
    np.testing.assert_array_equal(out.xy_px, ref.xy_px)  # the same centroids, to the bit
    np.testing.assert_array_equal(out.area_px, ref.area_px)
    np.testing.assert_array_equal(out.merged, ref.merged)
    np.testing.assert_array_equal(out.peak, ref.peak)
    np.testing.assert_allclose(out.roundness, ref.roundness, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.moments_px2, ref.moments_px2, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out.peak_count, ref.peak_count)


def test_detection_gives_the_references_centroids_on_mock_frames_with_ghosts_and_reflections() -> None:
    rig = make_preset("paper")
    renderer = MockRenderer(rig, get_scene("walk"), seed=3, ghosts_per_frame=4.0, static_reflections=3)
    n_blobs = n_merged = 0
    for k in range(0, 240, 12):
        for c in range(len(rig.cameras)):
            img = renderer.render(c, k)
            ref, out = both(lambda img=img, c=c, k=k: detect_blobs(img, c, k, 0))  # type: ignore[misc]
            assert_same_blobs(ref, out)
            n_blobs += len(ref)
            n_merged += int(ref.merged.sum())
    assert n_blobs > 2000 and n_merged > 0  # the batched, crowded and merged paths were all taken


def test_mock_frames_drawn_by_the_kernel_are_the_references_to_the_pixel() -> None:
    """The mock camera max-blends its blob stamps in one compiled call: the same image as one blob at a time,
    for static reflections, ghosts, every camera of two rigs, and stamps cut by the image border."""
    for preset, seed in (("paper", 0), ("ring", 5)):
        rig = make_preset(preset)
        renderer = MockRenderer(rig, get_scene("walk"), seed=seed, ghosts_per_frame=3.0, static_reflections=4)
        for k in range(0, 2400, 97):
            for c in range(len(rig.cameras)):
                ref, out = both(lambda r=renderer, c=c, k=k: r.render(c, k))  # type: ignore[misc]
                np.testing.assert_array_equal(out, ref)
    rng = np.random.default_rng(0)
    h, w = 480, 752
    u = np.concatenate([[-9.0, -2.4, 0.0, 0.49, w - 0.5, w + 1.7, w + 30.0], rng.uniform(-20, w + 20, 200)])
    v = np.concatenate([[-9.0, h - 0.51, 3.0, h + 2.2, -1.0, 240.0, 5.0], rng.uniform(-20, h + 20, 200)])
    d = np.concatenate([[4.0, 12.0, 1.0, 80.0, 30.0, 6.13, 2.2], rng.uniform(0.5, 40.0, 200)])
    ref = np.zeros((h, w), np.uint8)
    for x, y, dd in zip(u.tolist(), v.tolist(), d.tolist(), strict=True):
        _draw(ref, x, y, dd, 200)
    out = np.zeros((h, w), np.uint8)
    q, xi, yi, ix, iy = _stamp_indices(u, v, d)
    kernels.draw_stamps(out, _STAMP_BANKS.get(q, 200), q, xi, yi, ix, iy, SUBPIXEL)
    assert ref[0].any() and ref[:, -1].any()  # stamps cut by the border
    np.testing.assert_array_equal(out, ref)


def test_detection_same_on_crowded_touching_and_border_blobs() -> None:
    img = np.full((120, 200), 12, np.uint8)
    rng = np.random.default_rng(0)
    img += rng.integers(0, 6, img.shape, dtype=np.uint8)
    for x, y, r in [
        (10, 10, 3),
        (17, 10, 3),
        (60, 60, 4),
        (66, 62, 4),
        (0, 50, 3),
        (199, 119, 3),
        (120, 30, 12),
    ]:
        cv2.circle(img, (x, y), r, 230, -1)
    img[90:93, 150:152] = 255  # a 6 px blob
    img[100, 20] = 255  # a hot pixel (too small)
    cfg = DetectionConfig(max_area_px=1000)
    ref, out = both(lambda: detect_blobs(img, 1, 2, 3, cfg))
    assert_same_blobs(ref, out)
    assert len(ref) >= 6


def test_detection_same_on_real_camera_images() -> None:
    """OpenCV's real chessboard photographs: the white squares and glints make large, touching, irregular
    blobs (the slow path), the kind a real lens and sensor give."""
    cfg = DetectionConfig(threshold=200, max_area_px=5000, max_elongation=10.0, merge_elongation=1.2)
    seen = 0
    for path in sorted((DATA / "calib" / "opencv_stereo_chessboard_9x6").glob("*.jpg"))[:8]:
        img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        ref, out = both(lambda img=img: detect_blobs(img, 0, 0, 0, cfg))  # type: ignore[misc]
        assert_same_blobs(ref, out)
        seen += len(ref)
    assert seen > 0


def test_frame_set_detector_and_read_only_frames_give_the_same_blobs() -> None:
    rig = make_preset("paper")
    renderer = MockRenderer(rig, get_scene("walk"), seed=0)
    images = [renderer.render(c, 50) for c in range(len(rig.cameras))]
    for img in images:
        img.flags.writeable = False  # as frames in shared memory or a replay buffer are
    ids = [c.id for c in rig.cameras]
    with FrameSetDetector(2) as det:
        ref, out = both(lambda: det.detect(images, ids, 50, 0))
    for r, o in zip(ref, out, strict=True):
        assert_same_blobs(r, o)


def _bts_rig_and_points() -> tuple[list[Camera], list[np.ndarray]]:
    rig = load_rig_auto_pairs(BTS / "calibration.json", 0)
    frames, _, _ = npz_frames(BTS / "detections_2d.npz")
    index = {c.id: i for i, c in enumerate(rig.cameras)}
    per_cam: list[list[np.ndarray]] = [[np.zeros((0, 2))] for _ in rig.cameras]
    for _, blobs in frames:
        for b in blobs:
            per_cam[index[b.camera_id]].append(b.xy_px)
    return list(rig.cameras), [np.concatenate(p) for p in per_cam]


def test_undistortion_same_points_on_a_real_rig_and_a_strong_tangential_rational_lens() -> None:
    cams, uv = _bts_rig_and_points()
    und = Undistorter(cams)
    ref, out = both(lambda: und.normalized(uv))
    for r, o in zip(ref, out, strict=True):
        np.testing.assert_allclose(o, r, rtol=0, atol=1e-10)  # normalised units: ≪ 1e-6 px
    lens = make_preset("paper").cameras[0]
    dist = np.array([-0.3, 0.12, 0.002, -0.001, -0.02, 0.05, 0.01, 0.002])
    cam = Camera(lens.name, lens.id, lens.image_size, lens.K, dist, lens.R, lens.t_mm)
    grid = np.stack(np.meshgrid(np.linspace(0, 751, 40), np.linspace(0, 479, 30)), -1).reshape(1, -1, 2)
    grid[0, 5] = np.nan
    und2 = Undistorter([cam])
    ref2, out2 = both(lambda: und2.grid(grid))
    np.testing.assert_allclose(out2, ref2, rtol=0, atol=1e-9)
    assert np.isnan(out2[0, 5]).all()


def test_triangulation_same_positions_within_1e6_mm_on_real_data() -> None:
    rig = load_rig_auto_pairs(BTS / "calibration.json", 0)
    tri = RigTriangulator(rig.cameras)
    truth = np.load(BTS / "tracks_3d.npz")
    pts_mm = np.asarray(truth[next(iter(truth.keys()))], dtype=np.float64).reshape(-1, 3)
    pts_mm = pts_mm[np.isfinite(pts_mm).all(axis=1)][:400] * 1000.0  # vendor 3D is in metres
    uv = np.stack([c.project(pts_mm) for c in rig.cameras])  # (C, N, 2)
    uv[0, ::3] = np.nan
    uv[1:6, ::7] = np.nan  # some points seen by fewer than two cameras: NaN from both
    uv += np.random.default_rng(0).normal(0, 0.3, uv.shape)
    for refine in (False, True):
        ref, out = both(lambda refine=refine: tri.triangulate(uv, refine))  # type: ignore[misc]
        np.testing.assert_array_equal(np.isnan(out), np.isnan(ref))
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)
    P = np.stack([c.P for c in rig.cameras])
    dlt = Triangulator(P)
    ideal = np.stack([c.undistort_px(u) for c, u in zip(rig.cameras, uv, strict=True)])
    coef = dlt.coefficients(np.transpose(ideal, (1, 0, 2)))
    w = np.random.default_rng(1).uniform(0.5, 4.0, (coef.shape[2], len(rig.cameras))) * coef[4].T
    (x_ref, cov_ref), (x_out, cov_out) = both(lambda: dlt.solve_weighted(coef, w, 1e-9))
    np.testing.assert_allclose(x_out, x_ref, rtol=0, atol=1e-6)
    np.testing.assert_allclose(cov_out, cov_ref, rtol=1e-7, atol=1e-9)


def test_alpha_beta_filter_same_states_through_measured_predicted_and_new_markers() -> None:
    rng = np.random.default_rng(2)
    cfg = FilterConfig(alpha=0.6, beta=0.3, rate_hz=240.0, coast_v_decay=0.97, coast_a_decay=0.9)

    def run() -> list[np.ndarray]:
        f = AlphaBetaFilter(12, cfg)
        out = []
        for k in range(200):
            p_hat = f.predict()
            meas = 100.0 * np.sin(0.01 * k + np.arange(36).reshape(12, 3)) + rng.normal(0, 0.2, (12, 3))
            seen = rng.random(12) > 0.3
            seen[k % 12 : k % 12 + 2] = k < 20  # two markers acquired late
            meas[3] = np.nan if k % 17 == 0 else meas[3]
            dp = f.update(meas, seen, np.array([5.0, -2.0, np.nan]))
            out += [p_hat.copy(), dp.copy(), f.v_hat.copy(), f.a_hat.copy(), f.dv.copy(), f.da.copy()]
        return out

    rng_state = rng.bit_generator.state
    ref = run()
    rng.bit_generator.state = rng_state
    with kernels.use("numba"):
        out = run()
    for r, o in zip(ref, out, strict=True):
        np.testing.assert_allclose(o, r, rtol=1e-12, atol=1e-9, equal_nan=True)


def _track(mode: str, rig_blobs: tuple[object, list[str], list[list[Blobs2D]], float]) -> list[FusedFrame]:
    rig, labels, sets, rate = rig_blobs
    tracker = Tracker(rig, labels, mode=mode, rate_hz=rate)  # type: ignore[arg-type]
    return [tracker.step(b, b[0].frame_index, b[0].t_ns) for b in sets]


def _mock_take() -> tuple[object, list[str], list[list[Blobs2D]], float]:
    rig = make_preset("paper")
    scene = get_scene("walk")
    renderer = MockRenderer(rig, scene, seed=0, ghosts_per_frame=1.0)
    with kernels.use("numpy"):  # the same blobs into both trackers
        sets = [[detect_blobs(renderer.render(c, f), cam.id, f, round(f / scene.rate_hz * 1e9))
                 for c, cam in enumerate(rig.cameras)] for f in range(60, 180)]  # fmt: skip
    return rig, list(scene.labels), sets, scene.rate_hz


def _bts_take() -> tuple[object, list[str], list[list[Blobs2D]], float]:
    rig = load_rig_auto_pairs(BTS / "calibration.json", 0)
    frames, rate, labels = npz_frames(BTS / "detections_2d.npz")
    return rig, labels, [b for _, b in frames], rate


@pytest.mark.parametrize("mode", ["nview", "paper"])
@pytest.mark.parametrize("take", [_mock_take, _bts_take], ids=["mock", "bts_gait9"])
def test_whole_take_same_ids_and_positions_within_1e6_mm(
    mode: str, take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]]
) -> None:
    data = take()
    ref, out = both(lambda: _track(mode, data))
    assert sum(len(f) for f in ref) > 0
    for r, o in zip(ref, out, strict=True):
        np.testing.assert_array_equal(o.ids, r.ids)
        np.testing.assert_array_equal(o.marker_class, r.marker_class)
        np.testing.assert_allclose(o.p_mm, r.p_mm, rtol=0, atol=1e-6, equal_nan=True)


@pytest.mark.parametrize("take", [_mock_take, _bts_take], ids=["mock", "bts_gait9"])
def test_reidentification_pair_statistics_carry_and_marker_set_costs_are_the_references(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]],
) -> None:
    """Each frame set's update of the pairs' distance statistics and every marker-set cost of a candidate (the
    same bits), and the carry of the lost markers (`_follow_anchors`, Kabsch on their rigid partners measured
    now: within 1e-6 mm), from one state, both ways; n unknown, as the appliance runs."""
    rig, _labels, sets, rate = take()
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    mode = tracker.mode
    carry = mode._carry  # type: ignore[attr-defined]
    seen = {"lost": 0, "moved": 0, "pairs": 0, "costs": 0}

    def checked(lost: np.ndarray, measured: np.ndarray) -> None:
        before = mode.x.copy()  # type: ignore[attr-defined]

        def run() -> np.ndarray:
            mode.x[...] = before  # type: ignore[attr-defined]
            carry(lost, measured)
            return np.array(mode.x)  # type: ignore[attr-defined]

        ref, out = both(run)
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-6)
        mode.x[...] = ref  # type: ignore[attr-defined]  # the reference's state goes on
        seen["lost"] += lost.size
        seen["moved"] += int(np.any(ref[lost, :3] != before[lost, :3], axis=1).sum())

    stats = mode._pair_stats  # type: ignore[attr-defined]

    def stats_checked(measured: np.ndarray) -> None:
        names = ("pair_n", "pair_mean", "pair_m2")
        before = [getattr(mode, a).copy() for a in names]

        def run() -> list[np.ndarray]:
            for a, v in zip(names, before, strict=True):
                getattr(mode, a)[...] = v
            stats(measured)
            return [getattr(mode, a).copy() for a in names]

        ref, out = both(run)
        for r, o in zip(ref, out, strict=True):
            np.testing.assert_array_equal(o, r)  # Welford's arithmetic, to the bit
        seen["pairs"] += int((ref[0] != before[0]).sum())

    rigid_cost = mode._rigid_cost  # type: ignore[attr-defined]

    def cost_checked(
        slots: np.ndarray, X: np.ndarray, since: int = 0, *, paired: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ref, out = both(lambda: rigid_cost(slots, X, since, paired=paired))
        for r, o in zip(ref, out, strict=True):
            np.testing.assert_array_equal(o, r)  # the marker-set costs, to the bit
        seen["costs"] += int(ref[0].size)
        cost, n_rig, ok = ref
        return np.asarray(cost), np.asarray(n_rig), np.asarray(ok)

    mode._carry = checked  # type: ignore[attr-defined]
    mode._pair_stats = stats_checked  # type: ignore[attr-defined]
    mode._rigid_cost = cost_checked  # type: ignore[attr-defined]
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    assert seen["moved"] > 0 and seen["pairs"] > 0 and seen["costs"] > 0, seen  # each one ran


def _dense_take() -> tuple[object, list[str], list[list[Blobs2D]], float]:
    """A crowded cluster of markers with ghosts: many gates shared, cameras left to the Hungarian method."""
    rig = make_preset("paper")
    scene = get_scene("dense")
    renderer = MockRenderer(rig, scene, seed=1, ghosts_per_frame=3.0)
    with kernels.use("numpy"):
        sets = [[detect_blobs(renderer.render(c, f), cam.id, f, round(f / scene.rate_hz * 1e9))
                 for c, cam in enumerate(rig.cameras)] for f in range(0, 90)]  # fmt: skip
    return rig, list(scene.labels), sets, scene.rate_hz


@pytest.mark.parametrize("take", [_mock_take, _dense_take], ids=["mock", "dense"])
def test_blobs_holding_two_markers_are_the_references(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]],
) -> None:
    """`_double_blobs` (a blob one marker took, in which another marker without a blob in that camera predicts)
    both ways from one state, every frame set: the same views."""
    rig, _labels, sets, rate = take()
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    mode = tracker.mode
    double_blobs = mode._double_blobs  # type: ignore[attr-defined]
    seen = {"views": 0}

    def checked(fr: object, assign: np.ndarray) -> np.ndarray | None:
        ref, out = both(lambda: double_blobs(fr, assign))
        assert (ref is None) == (out is None)
        if ref is not None:
            np.testing.assert_array_equal(out, ref)
            seen["views"] += int(ref.sum())
        return ref  # type: ignore[no-any-return]

    mode._double_blobs = checked  # type: ignore[attr-defined]
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    if take is _dense_take:
        assert seen["views"] > 0  # blobs holding two markers were met


@pytest.mark.parametrize("take", [_mock_take, _bts_take], ids=["mock", "bts_gait9"])
def test_markers_one_camera_sees_are_corrected_as_the_reference_corrects_them(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]],
) -> None:
    """`_one_view` (a coasting marker corrected by the one blob a camera has of it) both ways from one state,
    every frame set: the same markers corrected, the same states to 1e-9."""
    rig, _labels, sets, rate = take()
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    mode = tracker.mode
    one_view = mode._one_view  # type: ignore[attr-defined]
    seen = {"corrected": 0}

    def checked(fr: object, rows: np.ndarray, tracked: np.ndarray, assign: np.ndarray) -> None:
        x0, p0 = mode.x.copy(), mode.P.copy()  # type: ignore[attr-defined]
        with kernels.use("numba"):
            one_view(fr, rows, tracked, assign)
        out_x, out_p, n_out = mode.x.copy(), mode.P.copy(), mode._stats["one_view"]  # type: ignore[attr-defined]
        mode.x[...], mode.P[...] = x0, p0  # type: ignore[attr-defined]
        one_view(fr, rows, tracked, assign)  # the reference (the take runs under kernels.use("numpy"))
        assert n_out == mode._stats["one_view"]  # type: ignore[attr-defined]
        np.testing.assert_allclose(out_x, mode.x, rtol=0, atol=1e-9)  # type: ignore[attr-defined]
        np.testing.assert_allclose(out_p, mode.P, rtol=1e-9, atol=1e-9)  # type: ignore[attr-defined]
        seen["corrected"] += n_out

    mode._one_view = checked  # type: ignore[attr-defined]
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    assert seen["corrected"] > 0  # markers one camera saw were met


@pytest.mark.parametrize("take", [_mock_take, _bts_take, _dense_take], ids=["mock", "bts_gait9", "dense"])
def test_nview_triangulation_with_outlier_rejection_is_the_references(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`triangulate_views` (Step 4) both ways on every batch a take asks for, tracked markers' and new
    candidates': the same views kept, the same points within 1e-6 mm, the same errors and covariances; and
    their summaries (consistent, views, RMS residual, camera bits) the same."""
    import fusion.nview.mode as nview_mode
    from fusion.nview import births
    from fusion.nview.views import summarize, triangulate_views

    rig, _labels, sets, rate = take()
    seen = {"points": 0, "dropped": 0}

    def checked(*args: Any) -> Any:
        ref, out = both(lambda: triangulate_views(*args))
        np.testing.assert_array_equal(out.used, ref.used)
        np.testing.assert_allclose(out.X, ref.X, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out.err, ref.err, rtol=0, atol=1e-6)
        np.testing.assert_allclose(out.cov, ref.cov, rtol=1e-6, atol=1e-9)
        ref_s, out_s = both(lambda: summarize(ref, args[4], args[5]))  # consistent, views, RMS px, cameras
        for o, r in zip(out_s, ref_s, strict=True):
            np.testing.assert_allclose(o, r, rtol=1e-12, atol=0, equal_nan=True)
        seen["points"] += len(ref.X)
        seen["dropped"] += int((args[2] & np.isfinite(args[1][..., 0])).sum() - ref.used.sum())
        return ref

    monkeypatch.setattr(nview_mode, "triangulate_views", checked)
    monkeypatch.setattr(births, "triangulate_views", checked)
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    assert seen["points"] > 0 and seen["dropped"] > 0  # outliers were rejected


@pytest.mark.parametrize("take", [_mock_take, _bts_take, _dense_take], ids=["mock", "bts_gait9", "dense"])
def test_frame_of_every_cameras_blobs_is_the_references(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]], monkeypatch: pytest.MonkeyPatch
) -> None:
    """`Frame.build` both ways on every frame set of a take, and with one camera's shape fields missing: the
    same ideal pixels, usable, merged and whole flags, and blob moments."""
    from dataclasses import replace

    from fusion.nview.blobs import Frame

    rig, _labels, sets, rate = take()
    build = Frame.build
    seen = {"sets": 0, "merged": 0}

    def same(*args: Any) -> None:
        ref, out = both(lambda: build(*args))
        assert out.any_merged == ref.any_merged
        for key in ("uv", "usable", "merged", "whole", "spread"):
            r, o = getattr(ref, key), getattr(out, key)
            assert (r is None) == (o is None), key
            if r is not None:
                np.testing.assert_array_equal(o, r, err_msg=key)
        seen["sets"] += 1
        seen["merged"] += ref.any_merged

    def checked(cams: Any, blobs: Any, norm: Any, split: float = 0.0) -> Frame:
        same(cams, blobs, norm, split)
        bare = replace(blobs[0], radius_px=np.zeros(0), roundness=np.zeros(0), merged=np.zeros(0, bool))
        same(cams, [bare, *blobs[1:]], norm, split)  # a camera that sent no shapes
        return build(cams, blobs, norm, split)

    monkeypatch.setattr(Frame, "build", checked)
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    assert seen["sets"] == 2 * len(sets)
    if take is _dense_take:
        assert seen["merged"] > 0


def test_cross_lines_and_pairwise_distances_are_the_references() -> None:
    """The rays' common perpendiculars (shared and per-pair origins, a parallel pair, a NaN ray) and the
    distances between rows (2D pixels and 3D points, a NaN row) both ways: the same midpoints, gaps and feet
    to 1e-9 mm, the same distances to the bit."""
    from fusion.subsystem import pairwise_distance
    from mvcap.geometry import midpoint_two_rays

    rng = np.random.default_rng(9)
    d1, d2 = rng.normal(size=(40, 3)), rng.normal(size=(40, 3))
    d2[3] = 2.0 * d1[3]  # parallel: NaN
    d1[5] = np.nan
    for o1, o2 in (
        (np.array([0.0, 0, 0]), np.array([1000.0, 0, 0])),
        (rng.normal(size=(40, 3)), rng.normal(size=(40, 3))),
    ):
        ref, out = both(lambda o1=o1, o2=o2: midpoint_two_rays(o1, d1, o2, d2, 1e-3))
        assert np.isnan(ref.gap_mm[[3, 5]]).all()
        for r, o in zip(ref, out, strict=True):
            np.testing.assert_allclose(o, r, rtol=1e-12, atol=1e-9, equal_nan=True)
    for k in (2, 3):
        a, b = rng.normal(size=(7, k)) * 100, rng.normal(size=(5, k)) * 100
        a[2] = np.nan
        ref, out = both(lambda a=a, b=b: pairwise_distance(a, b))
        np.testing.assert_array_equal(out, ref)


def test_mahalanobis_distances_are_the_references_with_broadcast_axes() -> None:
    """dᵀ S⁻¹ d both ways, as the births gate ask for it: one covariance per difference, and every marker's
    prediction against every candidate (M, K)."""
    from mvcap.geometry import mahalanobis

    rng = np.random.default_rng(5)
    A = rng.normal(0, 3, (4, 6, 3, 3))
    S = A @ A.transpose(0, 1, 3, 2) + np.eye(3)  # (M, K, 3, 3) positive definite, mm²
    for d, cov in (
        (rng.normal(0, 5, (4, 6, 3)), S),
        (rng.normal(0, 5, (4, 1, 3)), S),
        (rng.normal(0, 5, (6, 3)), S[0]),
    ):
        ref, out = both(lambda d=d, cov=cov: mahalanobis(d, cov))
        assert ref.shape == out.shape == np.broadcast_shapes(d.shape[:-1], cov.shape[:-2])
        np.testing.assert_allclose(out, ref, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("n_points", [6, 60], ids=["every-pair", "epipolar-pruned"])
def test_candidate_ray_pairs_are_the_references(n_points: int) -> None:
    """The cross lines of new candidates' ray pairs (Step 6a) both ways on the 8 paper cameras: markers in
    view plus stray blobs, few enough for every pair and so many that the epipolar constraint prunes them."""
    from fusion.nview.candidates import _PAIR_LIMIT, pair_candidates
    from mvcap.geometry import CameraStack

    rig = make_preset("paper")
    cams = CameraStack.of(rig.cameras)
    rng = np.random.default_rng(3)
    X = rng.uniform([-800, -800, 200], [800, 800, 1800], (n_points, 3))
    cam_of, xn = [], []
    for c, cam in enumerate(rig.cameras):
        uv, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R)[0], cam.t_mm, cam.K, None)
        uv = np.concatenate([uv[:, 0] + rng.normal(0, 0.3, (n_points, 2)), rng.uniform(0, 480, (3, 2))])
        xn.append((uv - cams.c[c]) / cams.f[c])
        cam_of += [c] * len(uv)
    cam, norm = np.array(cam_of), np.concatenate(xn)
    pairs = (len(cam) ** 2 - int((np.bincount(cam) ** 2).sum())) // 2
    assert (pairs > _PAIR_LIMIT) == (n_points == 60)
    ref, out = both(lambda: pair_candidates(cams, cam, norm, 10.0, 0.05, 100.0))
    assert len(ref[0]) >= n_points
    for r, o in zip(ref, out, strict=True):
        np.testing.assert_allclose(o, r, rtol=0, atol=1e-9)


@pytest.mark.parametrize("take", [_mock_take, _dense_take], ids=["mock", "dense"])
def test_merged_blobs_shared_and_the_noise_estimate_are_the_references(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]],
) -> None:
    """`_share_merged` (two predicted markers in one merged blob) and `_adapt_sigma` (σ from the residuals)
    both ways from one state, every frame set: the same blobs shared, the same split centroids, the same
    uncertain flags, the same σ."""
    rig, _labels, sets, rate = take()
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    mode: Any = tracker.mode
    share, adapt = mode._share_merged, mode._adapt_sigma
    seen = {"shared": 0, "sigma": 0}

    def shared(fr: Any, tracked: np.ndarray, assign: np.ndarray, uv: np.ndarray) -> None:
        a0, uv0, u0 = assign.copy(), uv.copy(), mode.uncertain.copy()
        with kernels.use("numba"):
            share(fr, tracked, assign, uv)
        out = (assign.copy(), uv.copy(), mode.uncertain.copy())
        assign[...], uv[...], mode.uncertain[...] = a0, uv0, u0
        share(fr, tracked, assign, uv)  # the reference (the take runs under kernels.use("numpy"))
        np.testing.assert_array_equal(out[0], assign)
        np.testing.assert_allclose(out[1], uv, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(out[2], mode.uncertain)
        seen["shared"] += int((assign != a0).sum())

    def adapted(*args: Any) -> None:
        sigma0 = mode.sigma_px
        with kernels.use("numba"):
            adapt(*args)
        out, mode.sigma_px = mode.sigma_px, sigma0
        adapt(*args)
        assert out == pytest.approx(mode.sigma_px, rel=1e-12)
        seen["sigma"] += out != sigma0

    mode._share_merged, mode._adapt_sigma = shared, adapted
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    if take is _dense_take:
        assert seen["shared"] > 0  # merged blobs were shared (σ stays on its floor there)
    else:
        assert seen["sigma"] > 0  # σ moved


@pytest.mark.parametrize("take", [_mock_take, _bts_take], ids=["mock", "bts_gait9"])
def test_nview_kalman_predict_and_update_are_the_references(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]],
) -> None:
    """`nview`'s filter steps both ways from one state, every frame set: the same states, covariances and
    smoothed accelerations to 1e-9 (mm, mm/s, mm²)."""
    rig, _labels, sets, rate = take()
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    mode: Any = tracker.mode
    seen = {"predicted": 0, "updated": 0}

    def checked(step: Callable[..., None], key: str) -> Callable[..., None]:
        def run(*args: Any) -> None:
            before = (mode.x.copy(), mode.P.copy(), mode.accel.copy())
            with kernels.use("numba"):
                step(*args)
            out = (mode.x.copy(), mode.P.copy(), mode.accel.copy())
            mode.x[...], mode.P[...], mode.accel[...] = before
            step(*args)  # the reference (the take runs under kernels.use("numpy"))
            for o, r in zip(out, (mode.x, mode.P, mode.accel), strict=True):
                np.testing.assert_allclose(o, r, rtol=1e-12, atol=1e-9)
            seen[key] += 1

        return run

    mode._predict = checked(mode._predict, "predicted")
    mode._update = checked(mode._update, "updated")
    with kernels.use("numpy"):
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    assert seen["predicted"] == len(sets) and seen["updated"] >= len(sets)


@pytest.mark.parametrize("take", [_mock_take, _bts_take, _dense_take], ids=["mock", "bts_gait9", "dense"])
def test_gating_and_assignment_give_the_references_blob_for_every_marker_and_camera(
    take: Callable[[], tuple[object, list[str], list[list[Blobs2D]], float]],
) -> None:
    rig, labels, sets, rate = take()
    tracker = Tracker(rig, labels, mode="nview", rate_hz=rate)  # type: ignore[arg-type]
    mode = tracker.mode
    assign_2d = mode._assign_2d  # type: ignore[attr-defined]
    seen = {"pairs": 0, "contested": 0}

    def checked(fr: object, tracked: np.ndarray) -> np.ndarray:
        def run() -> tuple[np.ndarray, ...]:
            assign = assign_2d(fr, tracked)
            return assign, mode._uv_pred, mode._jt_pred, mode._z_pred  # type: ignore[attr-defined]

        (ref, *ref_pred), (out, *out_pred) = both(run)
        np.testing.assert_array_equal(out, ref)  # the same blob of every marker in every camera
        for o, r in zip(out_pred, ref_pred, strict=True):  # the projections the later steps read
            np.testing.assert_allclose(o, r, rtol=1e-12, atol=1e-9)
        seen["pairs"] += int((ref >= 0).sum())
        seen["contested"] += int(_gated(mode, fr, tracked).left.size)
        return np.asarray(ref)

    mode._assign_2d = checked  # type: ignore[attr-defined]
    with kernels.use("numpy"):  # one state, the reference's; each frame set's assignment checked both ways
        for b in sets:
            tracker.step(b, b[0].frame_index, b[0].t_ns)
    assert seen["pairs"] > 0
    if take is _dense_take:
        assert seen["contested"] > 0  # the Hungarian cases were reached too


def _gated(m: Any, fr: Any, tracked: np.ndarray) -> kernels.GatedEdges:
    """`gate_assign` on what `_assign_2d` builds for these tracked markers (before its Hungarian step)."""
    cfg = m.config
    uv_pred, JT, z = m.cams.project_kc(m.x[tracked, :3], jacobian=True)
    MT = m.P[tracked, :3, :3] @ JT
    var = m.sigma_px**2 + cfg.gate_floor_px**2
    return kernels.gate_assign(
        fr.uv, uv_pred, MT, JT, z, var, cfg.gate_chi2, cfg.max_gate_px, cfg.min_depth_mm
    )


def test_backend_is_chosen_by_environment_and_a_bad_name_is_refused() -> None:
    code = "from mvcap import kernels; print(kernels.backend())"
    env = {**os.environ, "MVCAP_KERNELS": "numpy"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert res.stdout.strip() == "numpy"
    env["MVCAP_KERNELS"] = "fortran"
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    assert res.returncode != 0 and "MVCAP_KERNELS='fortran'" in res.stderr and "numba" in res.stderr
    with pytest.raises(ConfigError, match="choose one of numpy, numba"):
        kernels.set_backend("cuda")


def test_the_reference_runs_until_the_background_warm_up_has_loaded_every_kernel() -> None:
    """A service starts at once on the NumPy reference and switches when the kernels are loaded: nothing
    compiles while frames flow."""
    code = (
        "from mvcap import kernels\n"
        "assert not kernels.active()\n"
        "t = kernels.warm_up_in_background()\n"
        "assert kernels.warm_up_in_background() is None  # once per process\n"
        "t.join(600)\n"
        "assert kernels.active()\n"
        "from mvcap.kernels import _numba\n"
        "print(sum(len(getattr(_numba, k).signatures) for k in ('detect', 'undistort', 'triangulate', 'ab_update')))\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MVCAP_KERNELS"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=False)
    assert res.returncode == 0, res.stderr
    assert int(res.stdout) >= 5  # every live argument type loaded up front (detect: writable and read-only)


_NO_NEW_SPECIALISATION = """
import sys
import numpy as np
from numba.core.registry import CPUDispatcher
from drivers.mock import MockRenderer
from fusion.tracker import Tracker
from mvcap import kernels
from mvcap.detection import detect_blobs
from mvcap.kernels import _numba, _numba_post
from mvcap.messages import Blobs2D
from mvcap.presets import make_preset
from mvcap.world import get_scene

kernels.warm_up()
every = [(m.__name__, n, d) for m in (_numba, _numba_post) for n, d in vars(m).items() if isinstance(d, CPUDispatcher)]
before = {n: len(d.signatures) for _, n, d in every}
rig = make_preset("paper")
for name, ghosts, labelled in (("dense", 3.0, False), ("walk", 1.0, True)):
    scene = get_scene(name)
    renderer = MockRenderer(rig, scene, seed=1, ghosts_per_frame=ghosts)
    tracker = Tracker(rig, list(scene.labels) if labelled else [], mode="nview", rate_hz=scene.rate_hz)
    for f in range(0, 60):
        t_ns = round(f / scene.rate_hz * 1e9)
        # as a capture node delivers them: decoded from the wire, every array read-only
        blobs = [Blobs2D.from_bytes(detect_blobs(renderer.render(c, f), cam.id, f, t_ns).to_bytes())
                 for c, cam in enumerate(rig.cameras)]
        tracker.step(blobs, f, t_ns)
from mvcap.geometry import mahalanobis  # the births' gates: broadcast (read-only) views of their covariances
S = np.tile(np.eye(3), (2, 4, 1, 1))
mahalanobis(np.ones((2, 1, 3)), S), mahalanobis(np.ones((4, 3)), S), mahalanobis(np.ones((2, 4, 3)), S)
new = {n: len(d.signatures) - before[n] for _, n, d in every if len(d.signatures) != before[n]}
print(new)
sys.exit(1 if new else 0)
"""


def test_the_fusion_centre_on_decoded_blobs_compiles_nothing_after_the_warm_up() -> None:
    """A fresh process: warm_up, then `nview` with n unknown on the dense cluster with ghosts and with a prior
    n on the walk, from blobs decoded as a capture node sends them (read-only arrays): no kernel gains a
    specialisation (a new argument type or layout would be compiled in the live path)."""
    run = _fresh_process(_NO_NEW_SPECIALISATION)
    assert run.returncode == 0, f"compiled after the warm-up: {run.stdout} {run.stderr[-2000:]}"


_CAPTURE_ONLY = """
import sys
import numpy as np
from drivers.mock import MockRenderer
from mvcap import kernels
from mvcap.detection import detect_blobs
from mvcap.kernels import _numba
from mvcap.presets import make_preset
from mvcap.world import get_scene

assert kernels.is_cached()
kernels.warm_up(capture_only=True)
assert kernels.active()
loaded = len(_numba.detect.signatures)
assert loaded > 0 and len(_numba.triangulate_views.signatures) == 0  # the fusion kernels not loaded
rig = make_preset("paper")
renderer = MockRenderer(rig, get_scene("walk"), seed=0)
for c in range(len(rig.cameras)):
    img = renderer.render(c, 80)
    img.flags.writeable = False  # as a replay or shared memory hands frames over
    assert len(detect_blobs(img, c, 80, 0)) > 0
sys.exit(0 if len(_numba.detect.signatures) == loaded else 1)
"""


def test_a_capture_node_loads_its_own_kernels_and_detects_with_them() -> None:
    """`warm_up(capture_only=True)`, as the capture nodes' fork server and each node start: detection and the
    mock's stamps loaded and active, the fusion kernels left in the cache, frames detected by the loaded
    kernel with nothing compiled."""
    kernels.warm_up()  # the cache filled from this source (the stamp `is_cached` reads)
    run = _fresh_process(_CAPTURE_ONLY)
    assert run.returncode == 0, run.stderr[-2000:]


def _fresh_process(code: str) -> subprocess.CompletedProcess[str]:
    """`code` run by a new interpreter in the checkout's root (its own kernels' state: nothing loaded yet)."""
    root = Path(__file__).resolve().parent.parent
    return subprocess.run(
        [sys.executable, "-c", code], check=False, cwd=root, capture_output=True, text=True, timeout=600
    )


def test_odd_widths_and_unaligned_buffers_detect_the_same_and_compile_nothing_new() -> None:
    from mvcap.kernels import _numba

    before = len(_numba.detect.signatures)
    rig = make_preset("paper")
    frame = MockRenderer(rig, get_scene("walk"), seed=0).render(2, 80)
    raw = np.frombuffer(b"\0" + frame.tobytes(), np.uint8)[1:].reshape(frame.shape)  # 1 byte off: unaligned
    for img in (frame[:, :747].copy(), raw, frame[1:, :]):
        ref, out = both(lambda img=img: detect_blobs(img, 0, 0, 0))  # type: ignore[misc]
        assert_same_blobs(ref, out)
        assert len(ref) > 0
    assert len(_numba.detect.signatures) == before  # no JIT compilation after the warm-up
