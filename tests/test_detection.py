"""Marker detection measured against the mock camera's truth, and its size/shape rules on drawn blobs."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from drivers.mock import MockRenderer
from mvcap.detection import DetectionConfig, detect_blobs
from mvcap.errors import ConfigError
from mvcap.presets import make_preset
from mvcap.world import Scene, get_scene


@pytest.fixture(scope="module")
def renderer() -> MockRenderer:
    return MockRenderer(make_preset("paper"), get_scene("walk"), seed=0)


def _match(truth: np.ndarray, found: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    dist = np.linalg.norm(truth[:, None] - found[None], axis=2)
    rows, cols = linear_sum_assignment(dist)
    return rows, cols, dist[rows, cols]


def test_centroids_match_truth_to_a_twentieth_of_a_pixel(renderer: MockRenderer) -> None:
    errors: list[float] = []
    isolated_found = isolated = 0
    for k in range(0, 2400, 160):
        for c in range(8):
            truth = renderer.truth_px(c, k)
            truth = truth[np.isfinite(truth[:, 0])]
            blobs = detect_blobs(renderer.render(c, k), c, k, 0)
            assert blobs.camera_id == c and blobs.frame_index == k
            if len(truth) == 0:
                continue
            sep = np.linalg.norm(truth[:, None] - truth[None], axis=2)
            np.fill_diagonal(sep, np.inf)
            alone = sep.min(axis=1) > 8  # markers not touching another marker in this image
            rows, _, dist = _match(truth, blobs.xy_px)
            ok = dist < 1.0
            isolated += int(alone.sum())
            isolated_found += int((alone[rows] & ok).sum())
            errors += dist[alone[rows] & ok].tolist()
    assert isolated > 1000
    assert isolated_found == isolated  # every visible marker is found
    assert np.mean(errors) <= 0.05
    assert np.max(errors) < 0.2


def test_ghosts_are_blobs_unless_their_size_or_shape_rules_them_out() -> None:
    scene = get_scene("walk")
    r = MockRenderer(make_preset("paper"), scene, seed=5, ghosts_per_frame=8)
    kept = rejected = 0
    for k in (10, 500, 900):
        for c in (0, 3, 6):
            blobs = detect_blobs(r.render(c, k), c, k, 0)
            g = r.ghosts(c, k)
            truth = r.truth_px(c, k)
            truth = truth[np.isfinite(truth[:, 0])]
            reach = g.diameter_px / 2 + np.where(g.elongated, 2.7 * g.diameter_px, 0.0)  # streaks are long
            centres = np.concatenate([truth, g.xy_px])
            reaches = np.concatenate([np.full(len(truth), 5.0), reach])
            for i, ((x, y), d, streak) in enumerate(zip(g.xy_px, g.diameter_px, g.elongated, strict=True)):
                gap = np.linalg.norm(centres - [x, y], axis=1) - reaches - reach[i]
                gap[len(truth) + i] = np.inf
                if gap.min() < 8:  # touching a marker or another ghost: a merged blob, tested elsewhere
                    continue
                near = np.linalg.norm(blobs.xy_px - [x, y], axis=1) < 1.5 if len(blobs) else np.zeros(0, bool)
                marker_like = 3.0 <= d <= 6.0 and not streak
                if marker_like:
                    assert near.any(), f"marker-sized ghost at {x:.1f},{y:.1f} (d={d}) not detected"
                    kept += 1
                elif d in {1.0, 30.0} or streak:
                    assert not near.any(), f"ghost d={d} streak={streak} should be rejected"
                    rejected += 1
    assert kept > 5 and rejected > 5


def _canvas() -> np.ndarray:
    rng = np.random.default_rng(0)
    return np.clip(rng.normal(12, 2, (200, 300)), 0, 255).astype(np.uint8)


def test_rejects_too_small_too_large_and_elongated_blobs() -> None:
    img = _canvas()
    img[20, 20] = 250  # hot pixel
    cv2.circle(img, (100, 100), 30, 240, -1)  # a lamp: ~2800 px
    cv2.line(img, (180, 40), (260, 70), 240, 3)  # a streak
    cv2.circle(img, (60, 160), 3, 240, -1)  # one real marker
    blobs = detect_blobs(img, 0, 0, 0)
    assert len(blobs) == 1
    assert blobs.xy_px[0] == pytest.approx([60, 160], abs=0.05)
    assert blobs.roundness[0] > 0.9 and not blobs.merged[0]
    loose = detect_blobs(img, 0, 0, 0, DetectionConfig(max_area_px=5000, max_elongation=20))
    assert len(loose) == 3  # the size and shape rules, not the threshold, rejected them


def test_markers_by_the_frame_edges_are_measured_like_any_other() -> None:
    """Blobs whose 13 px window leaves the frame, or that sit alone at its first or last column."""
    img = _canvas()
    centres = [(4.3, 100.6), (295.2, 40.4), (150.5, 3.7), (150.4, 196.2), (80.2, 120.7)]
    for x, y in centres:
        cv2.circle(img, (round(x * 16), round(y * 16)), 3 * 16, 230, -1, cv2.LINE_AA, 4)
    blobs = detect_blobs(img, 0, 0, 0)
    assert len(blobs) == len(centres)
    _, _, dist = _match(np.array(centres), blobs.xy_px)
    assert dist.max() < 0.1 and not blobs.merged.any()  # cv2.circle draws to ≈ 0.05 px


def test_a_blob_s_area_and_peak_are_its_own_not_a_close_neighbour_s() -> None:
    """A brighter dot inside a marker's 13 px window but outside its padded box is a separate blob and adds
    nothing to the marker's area or peak."""
    alone, pair = _canvas(), _canvas()
    for img in (alone, pair):
        cv2.circle(img, (100, 100), 2, 150, -1)
    pair[99:102, 106:108] = 250  # 6 px right of the marker: in its window, beyond its 2 px padding
    a, b = (
        detect_blobs(alone, 0, 0, 0, DetectionConfig(min_area_px=1)),
        detect_blobs(pair, 0, 0, 0, DetectionConfig(min_area_px=1)),
    )
    assert len(a) == 1 and len(b) == 2
    marker = int(np.argmin(np.abs(b.xy_px[:, 0] - 100)))
    assert b.area_px[marker] == a.area_px[0] and b.peak[marker] == a.peak[0] == 150
    assert b.xy_px[marker] == pytest.approx(a.xy_px[0], abs=1e-9)


def test_flags_and_splits_two_touching_markers() -> None:
    img = _canvas()
    left, right = (120.3, 90.6), (127.7, 91.4)
    for x, y in (left, right):
        cv2.circle(img, (round(x * 16), round(y * 16)), 4 * 16, 230, -1, cv2.LINE_AA, 4)
    blobs = detect_blobs(img, 0, 0, 0)
    assert len(blobs) == 2 and blobs.merged.all()
    found = blobs.xy_px[np.argsort(blobs.xy_px[:, 0])]
    assert found == pytest.approx(np.array([left, right]), abs=0.6)


def test_flags_two_markers_overlapping_in_a_rendered_view() -> None:
    """Two markers seen one behind the other merge in the image: the detector says so."""
    rig = make_preset("paper")
    cam = rig.cameras[0]
    base = cam.center_mm + 3000 * cam.optical_axis
    pos = np.stack([base, base + 5.0 * cam.R[0] * 3000 / 500])[None]  # ~5 px apart at 3 m
    r = MockRenderer(rig, Scene("pair", 30.0, pos, ("m1", "m2"), marker_diameter_mm=25.0))
    blobs = detect_blobs(r.render(0, 0), 0, 0, 0)
    assert blobs.merged.all() and len(blobs) == 2


def test_blobs_report_their_second_moments_and_peak_count() -> None:
    """Each blob says its shape: one marker is one round peak; two markers 3 px apart merge into one blob the
    detector leaves whole, elongated along the pair, with two peaks; 5 px apart it splits them, and both halves
    keep the double's two peaks; 8 px apart they are two round blobs of one peak each."""
    rig = make_preset("paper")
    cam = rig.cameras[0]
    base = cam.center_mm + 3000 * cam.optical_axis
    found = {}
    for sep_px in (0.0, 3.0, 5.0, 8.0):
        pts = [base] if sep_px == 0 else [base, base + sep_px * cam.R[0] * 3000 / 500]  # along image x
        labels = tuple(f"m{i}" for i in range(len(pts)))
        r = MockRenderer(rig, Scene("pair", 30.0, np.stack(pts)[None], labels, marker_diameter_mm=25.0))
        found[sep_px] = detect_blobs(r.render(0, 0), 0, 0, 0)
    one = found[0.0]
    assert len(one) == 1 and one.peak_count.tolist() == [1]
    assert one.moments_px2[0, 0] == pytest.approx(one.moments_px2[0, 2], rel=0.1)  # round: σxx² ≈ σyy²
    assert abs(one.moments_px2[0, 1]) < 0.1 * one.moments_px2[0, 0]
    whole = found[3.0]
    assert len(whole) == 1 and whole.merged.all() and whole.peak_count.tolist() == [2]
    assert whole.moments_px2[0, 0] > 2 * whole.moments_px2[0, 2]  # long along the pair (image x)
    assert len(found[5.0]) == 2 and found[5.0].peak_count.tolist() == [2, 2]
    assert len(found[8.0]) == 2 and found[8.0].peak_count.tolist() == [1, 1]


def test_empty_frame_and_bad_config() -> None:
    assert len(detect_blobs(_canvas(), 1, 2, 3)) == 0
    with pytest.raises(ConfigError, match="threshold"):
        DetectionConfig(threshold=300)
    with pytest.raises(ConfigError, match="min_area_px"):
        DetectionConfig(min_area_px=50, max_area_px=10)
    with pytest.raises(ConfigError, match="uint8"):
        detect_blobs(np.zeros((10, 10), np.float32), 0, 0, 0)
