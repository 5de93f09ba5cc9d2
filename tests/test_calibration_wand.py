"""Whole-rig wand calibration on the mock `wand` scene through the `paper` rig, 0.1 px detection noise."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.bundle import triangulate_frames
from calibration.init import check_links
from calibration.solve import WandCalibration, calibrate_wand
from calibration.synthetic import compare_rigs, perturb_rig, project_scene
from calibration.wand import WandSpec, find_wand, framesets_from_arrays, wand_observations
from mvcap.errors import CalibrationError, ConfigError
from mvcap.geometry import Rig
from mvcap.presets import make_preset
from mvcap.world import get_scene

SPEC = WandSpec()


@pytest.fixture(scope="module")
def truth() -> Rig:
    return make_preset("paper")


@pytest.fixture(scope="module")
def wand_uv(truth: Rig) -> np.ndarray:
    scene = get_scene("wand:frames=6000", seed=0)
    return project_scene(truth, scene.positions_mm[::15], noise_px=0.1, seed=1)  # 400 frames


@pytest.fixture(scope="module")
def from_perturbed(truth: Rig, wand_uv: np.ndarray) -> WandCalibration:
    return calibrate_wand(perturb_rig(truth, 50.0, 2.0, seed=2), wand_uv, SPEC)


@pytest.fixture(scope="module")
def from_scratch(truth: Rig, wand_uv: np.ndarray) -> WandCalibration:
    return calibrate_wand(truth, wand_uv, SPEC, use_initial_poses=False)


def test_wand_scene_is_registered_and_seen_by_every_camera(truth: Rig, wand_uv: np.ndarray) -> None:
    scene = get_scene("wand", seed=0)
    assert scene.labels == ("wand_0", "wand_120", "wand_500")
    lengths = np.linalg.norm(scene.positions_mm[:, 2] - scene.positions_mm[:, 0], axis=1)
    np.testing.assert_allclose(lengths, 500.0)
    seen = np.all(np.isfinite(wand_uv[..., 0]), axis=2).sum(axis=0)
    assert np.all(seen > 300)


def test_find_wand_orders_markers_and_ignores_clutter(truth: Rig, wand_uv: np.ndarray) -> None:
    cam = truth.cameras[0]
    uv = wand_uv[10, 0]
    rng = np.random.default_rng(0)
    blobs = np.vstack([uv[::-1], rng.uniform([0, 0], [752, 480], (3, 2))])  # shuffled + 3 stray blobs
    found = find_wand(blobs, SPEC, cam)
    assert found is not None
    np.testing.assert_allclose(found, uv)
    assert find_wand(uv[:2], SPEC, cam) is None
    # Two wands in one image are ambiguous: skipped, not guessed.
    assert find_wand(np.vstack([uv, uv + np.array([200.0, 0.0])]), SPEC, cam) is None


def test_symmetric_wand_is_refused() -> None:
    with pytest.raises(ConfigError, match="symmetric"):
        WandSpec.parse("0,250,500")


def test_blob_tables_become_wand_observations(truth: Rig, wand_uv: np.ndarray) -> None:
    f, c, k, _ = wand_uv[:20].shape
    frame = np.repeat(np.arange(f), c * k)
    cam = np.tile(np.repeat(np.arange(c), k), f)
    xy = wand_uv[:20].reshape(-1, 2)
    uv, frames = wand_observations(framesets_from_arrays(frame, cam, xy), truth, SPEC)
    np.testing.assert_array_equal(frames, np.arange(20))
    found = np.isfinite(uv)
    np.testing.assert_allclose(uv[found], wand_uv[:20][found])
    # Only wands seen nearly end-on (< 10 px long in the image) or partly out of view are skipped.
    assert found.mean() > 0.85


def test_from_perturbed_rig_meets_accuracy(truth: Rig, from_perturbed: WandCalibration) -> None:
    report = from_perturbed.report
    assert report["reprojection_rms_px"] <= 0.15
    cmp = compare_rigs(from_perturbed.rig, truth)
    assert cmp.position_err_mm.max() < 1.0
    assert cmp.angle_err_deg.max() < 0.05
    assert abs(cmp.scale - 1) < 2e-4  # the wand length fixes the scale
    figures = from_perturbed.rig.meta["calibration"]
    assert isinstance(figures, dict)
    assert figures["reprojection_rms_px"] == report["reprojection_rms_px"]


def test_wand_length_spread_comes_from_detection_noise_not_calibration(
    truth: Rig, wand_uv: np.ndarray, from_perturbed: WandCalibration
) -> None:
    # Independent triangulation of noisy blobs: the calibrated rig does as well as the true one.
    sd_true = np.std(np.linalg.norm(np.diff(triangulate_frames(truth, wand_uv)[:, [0, 2]], axis=1), axis=2))
    sd_cal = from_perturbed.report["wand"]["length_sd_mm"]
    assert sd_cal < 1.05 * sd_true
    # Error due to the calibration alone (noise-free blobs): ≤ 0.3 mm.
    scene = get_scene("wand:frames=6000", seed=0)
    clean = project_scene(truth, scene.positions_mm[::15], noise_px=0.0)
    pts = triangulate_frames(from_perturbed.rig, clean)
    lengths = np.linalg.norm(pts[:, 2] - pts[:, 0], axis=1)
    assert np.std(lengths) <= 0.3
    assert abs(np.mean(lengths) - 500.0) < 0.3


def test_from_scratch_converges_to_the_same_rig(
    truth: Rig, from_perturbed: WandCalibration, from_scratch: WandCalibration
) -> None:
    cmp = compare_rigs(from_scratch.rig, truth)
    assert cmp.position_err_mm.max() < 1.0
    assert cmp.angle_err_deg.max() < 0.05
    same = compare_rigs(from_scratch.rig, from_perturbed.rig, with_scale=False)
    assert same.position_err_mm.max() < 0.05
    assert from_scratch.report["solver"]["initialisation"] == "pairwise essential matrices"


def test_same_input_gives_identical_rig(
    truth: Rig, wand_uv: np.ndarray, from_scratch: WandCalibration
) -> None:
    again = calibrate_wand(truth, wand_uv, SPEC, use_initial_poses=False)
    for a, b in zip(again.rig.cameras, from_scratch.rig.cameras, strict=True):
        np.testing.assert_array_equal(a.R, b.R)
        np.testing.assert_array_equal(a.t_mm, b.t_mm)


def test_downstream_triangulation_with_calibrated_rig_is_within_10_percent(
    truth: Rig, from_perturbed: WandCalibration
) -> None:
    # Markers of a walking actor (the `walk` scene when the world helper's actor is present, else random points).
    try:
        pos = get_scene("walk", seed=3).positions_mm[::20].reshape(-1, 3)
    except ConfigError:
        pos = np.random.default_rng(3).uniform([-1000, -1000, 100], [1000, 1000, 1800], (3000, 3))
    pos = pos[np.all(np.isfinite(pos), axis=1)][None]
    uv = project_scene(truth, pos, noise_px=0.1, seed=4)
    err_true = np.linalg.norm(triangulate_frames(truth, uv)[0] - pos[0], axis=1)
    # The calibrated world is anchored to the perturbed start: compare after the similarity alignment.
    from calibration.synthetic import umeyama

    src = np.stack([c.center_mm for c in from_perturbed.rig.cameras])
    dst = np.stack([c.center_mm for c in truth.cameras])
    s, R, t = umeyama(src, dst)
    est = triangulate_frames(from_perturbed.rig, uv)[0]
    err_cal = np.linalg.norm(s * est @ R.T + t - pos[0], axis=1)
    ok = np.isfinite(err_true) & np.isfinite(err_cal)
    rmse_true = np.sqrt(np.mean(err_true[ok] ** 2))
    rmse_cal = np.sqrt(np.mean(err_cal[ok] ** 2))
    assert rmse_cal <= 1.10 * rmse_true


def test_camera_that_shares_too_few_frames_is_named(truth: Rig, wand_uv: np.ndarray) -> None:
    uv = wand_uv.copy()
    uv[5:, 4] = np.nan  # camera e saw the wand in only 5 frames
    with pytest.raises(
        CalibrationError, match=r"camera\(s\) e .*Wave the wand more in front of camera\(s\) e"
    ):
        check_links(truth, uv)
    with pytest.raises(CalibrationError, match="camera"):
        calibrate_wand(truth, uv, SPEC, use_initial_poses=False)


def test_report_has_per_camera_pair_wand_and_coverage(from_perturbed: WandCalibration) -> None:
    r = from_perturbed.report
    assert set(r["cameras"]) == set("abcdefgh")
    # 400 frames × 3 markers; a few wand positions leave the edge cameras' images.
    assert all(1150 <= c["points"] <= 1200 for c in r["cameras"].values())
    assert set(r["pairs"]) == {"a-b", "c-d", "e-f", "g-h"}
    assert all(p["rms_px"] < 0.15 for p in r["pairs"].values())
    assert 0 < r["coverage"]["share"] <= 1
    assert r["status"] in ("pass", "warn")
    assert abs(r["wand"]["length_mean_mm"] - 500) < 0.5


def test_wand_from_rendered_mock_images_and_blob_detection(truth: Rig) -> None:
    mock = pytest.importorskip("drivers.mock")
    detection = pytest.importorskip("mvcap.detection")
    scene = get_scene("wand:frames=3000", seed=0)
    renderer = mock.MockRenderer(truth, scene, seed=0)
    framesets = [
        [detection.detect_blobs(renderer.render(ci, f), cam.id, f, 0) for ci, cam in enumerate(truth.cameras)]
        for f in range(0, 3000, 10)
    ]
    uv, _ = wand_observations(framesets, truth, SPEC)
    cal = calibrate_wand(perturb_rig(truth, 50.0, 2.0, seed=2), uv, SPEC)
    cmp = compare_rigs(cal.rig, truth)
    assert cal.report["reprojection_rms_px"] < 0.15
    assert cmp.position_err_mm.max() < 1.0
    assert cmp.angle_err_deg.max() < 0.05
