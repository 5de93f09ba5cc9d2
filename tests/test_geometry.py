"""Camera model, presets and rig files, checked against OpenCV and against a real vendor calibration."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.errors import DataFileError, GeometryError
from mvcap.geometry import Camera, Undistorter, kabsch, midpoint_two_rays, proper_rotation, triangulate_dlt
from mvcap.presets import make_preset
from mvcap.rigfile import load_rig, save_rig


def _camera(dist: list[float]) -> Camera:
    rng = np.random.default_rng(1)
    R, _ = cv2.Rodrigues(rng.normal(size=3) * 0.3)
    K = np.array([[610.0, 0.4, 371.0], [0.0, 605.0, 243.0], [0, 0, 1]])
    return Camera(
        "a",
        0,
        (752, 480),
        K,
        np.array(dist),
        np.asarray(R, dtype=np.float64),
        np.array([30.0, -50.0, 3000.0]),
    )


@pytest.mark.parametrize(
    "dist",
    [
        [],
        [-0.3, 0.1, 0.001, -0.002],
        [-0.28, 0.05, 0.001, -0.0005, 0.02],
        [-0.2, 0.05, 0.001, 0.001, 0.01, 0.1, 0.01, 0.002],
        [0.1, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.001, 0.0, 0.002, 0.0],
    ],
)
def test_projection_matches_opencv(dist: list[float]) -> None:
    cam = _camera(dist)
    pts = np.random.default_rng(2).uniform(-800, 800, size=(200, 3))
    ours = cam.project(pts)
    ref, _ = cv2.projectPoints(pts, cam.rvec, cam.t_mm, cam.K, cam.dist if cam.dist.size else None)
    assert np.max(np.abs(ours - ref.reshape(-1, 2))) < 1e-6


def test_undistort_and_rays_invert_projection() -> None:
    cam = _camera([-0.28, 0.05, 0.001, -0.0005, 0.02])
    pts = np.random.default_rng(3).uniform(-600, 600, size=(50, 3))
    uv = cam.project(pts)
    origin, dirs = cam.rays(uv)
    to_pts = pts - origin
    to_pts /= np.linalg.norm(to_pts, axis=1, keepdims=True)
    assert np.max(np.linalg.norm(dirs - to_pts, axis=1)) < 1e-9


def test_triangulation_midpoint_and_dlt_recover_points() -> None:
    rig = make_preset("paper")
    pts = np.random.default_rng(4).uniform([-500, -500, 200], [500, 500, 1600], size=(25, 3))
    a, b = rig.cameras[0], rig.cameras[1]
    oa, da = a.rays(a.project(pts))
    ob, db = b.rays(b.project(pts))
    mid, gap, _, _ = midpoint_two_rays(oa, da, ob, db)
    assert np.max(np.abs(mid - pts)) < 1e-6 and np.max(gap) < 1e-6
    P = np.stack([c.P for c in rig.cameras])
    uv = np.stack([c.undistort_px(c.project(pts)) for c in rig.cameras], axis=1)
    uv[::3, 2:5] = np.nan  # some views unseen
    assert np.max(np.abs(triangulate_dlt(P, uv) - pts)) < 1e-6


def _rotation(rng: np.random.Generator) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return np.asarray(q * np.sign(np.linalg.det(q)))


def test_kabsch_recovers_a_pose_and_a_scale_and_never_a_mirror() -> None:
    rng = np.random.default_rng(5)
    body_mm = rng.uniform(-80, 80, size=(6, 3))
    r_true, t_true = _rotation(rng), np.array([120.0, -40.0, 1500.0])
    world_mm = body_mm @ r_true.T + t_true + rng.normal(scale=0.1, size=(6, 3))
    r, t, s = kabsch(body_mm, world_mm)
    assert s == 1.0 and np.abs(r - r_true).max() < 5e-3 and np.abs(t - t_true).max() < 0.5  # 0.1 mm noise
    r, t, s = kabsch(body_mm, 1.25 * body_mm @ r_true.T + t_true, scale=True)  # a similarity
    assert s == pytest.approx(1.25) and np.abs(r - r_true).max() < 1e-9
    mirrored = body_mm * np.array([1.0, 1.0, -1.0])  # no rotation maps the points onto their mirror image
    r, _, _ = kabsch(body_mm, mirrored)
    assert np.linalg.det(r) == pytest.approx(1.0) and np.abs(r @ r.T - np.eye(3)).max() < 1e-12


def test_proper_rotation_batched_equals_one_by_one_and_gives_the_residual() -> None:
    rng = np.random.default_rng(6)
    src = rng.normal(scale=100.0, size=(40, 5, 3))
    dst = np.einsum("bij,bkj->bki", np.stack([_rotation(rng) for _ in range(40)]), src)
    dst[::4, :, 2] *= -1.0  # some reflections
    a = src - src.mean(axis=1, keepdims=True)
    b = dst - dst.mean(axis=1, keepdims=True)
    r, sv = proper_rotation(np.einsum("bki,bkj->bij", a, b))
    assert np.allclose(np.linalg.det(r), 1.0)
    for i in range(40):
        r_i, _, _ = kabsch(src[i], dst[i])
        np.testing.assert_allclose(r[i], r_i, atol=1e-12)
    residual = b - np.einsum("bij,bkj->bki", r, a)  # Σ|a|² + Σ|b|² − 2 Σ sv: the summed squared residual
    ss = (a * a).sum(axis=(1, 2)) + (b * b).sum(axis=(1, 2)) - 2.0 * sv.sum(axis=1)
    np.testing.assert_allclose(ss, (residual * residual).sum(axis=(1, 2)), atol=1e-6)


def test_undistorter_of_a_pinhole_rig_gives_camera_undistort_bit_for_bit() -> None:
    """The tracker's batched undistortion (`Undistorter`) and `Camera.undistort` agree to the last bit on
    cameras without distortion, so retracking a take through either gives the same tracks (a 1-ulp difference
    once flipped a tie between two tracks in `bench/compare_fusion.sh`'s cmu85_ring, paper mode)."""
    rig = make_preset("ring")
    rng = np.random.default_rng(7)
    px = [rng.uniform(0, 752, size=(int(n), 2)) for n in rng.integers(0, 40, size=len(rig.cameras))]
    px[1][::5] = np.nan
    for got, cam, p in zip(Undistorter(rig.cameras).normalized(px), rig.cameras, px, strict=True):
        np.testing.assert_array_equal(got, cam.undistort(p))


@pytest.mark.parametrize("kind", ["paper", "ring"])
def test_presets_see_the_volume(kind: str) -> None:
    rig = make_preset(kind)
    assert len(rig) == 8 and rig.pairs == ((0, 1), (2, 3), (4, 5), (6, 7))
    vol = np.random.default_rng(5).uniform([-900, -900, 0], [900, 900, 1750], size=(500, 3))
    for cam in rig.cameras:
        assert np.all(cam.depth_mm(vol) > 500)
        assert np.linalg.norm(cam.center_mm[:2]) <= 2500.0 + 1e-6  # on the walls of the paper's 5 m room
        assert cam.in_image(cam.project(vol)).mean() > 0.97, cam.name


def test_preset_placed_around_a_y_up_motion() -> None:
    lo, hi = np.array([-2000.0, 0.0, -500.0]), np.array([2500.0, 1800.0, 700.0])
    rig = make_preset("ring", lo, hi, up_axis="y")
    vol = np.random.default_rng(6).uniform(lo, hi, size=(300, 3))
    for cam in rig.cameras:
        assert cam.in_image(cam.project(vol)).mean() > 0.97
        assert cam.center_mm[1] > hi[1]  # cameras above the motion, along +Y


def test_rig_file_round_trips(tmp_path: Path) -> None:
    rig = make_preset("paper")
    path = tmp_path / "rig.json"
    save_rig(rig, path)
    back = load_rig(path)
    assert [c.name for c in back.cameras] == [c.name for c in rig.cameras]
    assert back.pairs == rig.pairs and back.up_axis == rig.up_axis
    for c0, c1 in zip(rig.cameras, back.cameras, strict=True):
        for attr in ("K", "dist", "R", "t_mm"):
            np.testing.assert_array_equal(getattr(c0, attr), getattr(c1, attr))
        assert c0.image_size == c1.image_size


def test_bad_rig_files_name_the_problem(tmp_path: Path) -> None:
    p = tmp_path / "bad.json"
    with pytest.raises(DataFileError, match="no such rig file"):
        load_rig(p)
    p.write_text("{not json")
    with pytest.raises(DataFileError, match=r"bad\.json"):
        load_rig(p)
    p.write_text(
        '{"format": "mvcap-rig", "schema_version": 1, "cameras": [{"name": "a", "image_size": [10, 10], "K": [[1,0,0],[0,1,0]], "R": [[1,0,0],[0,1,0],[0,0,1]], "t": [0,0,0]}]}'
    )
    with pytest.raises(DataFileError, match=r"camera a: K must have shape \(3, 3\)"):
        load_rig(p)
    with pytest.raises(GeometryError, match="not a rotation"):
        Camera("x", 0, (10, 10), np.eye(3), np.zeros(5), np.diag([1.0, 1.0, -1.0]), np.zeros(3))


BTS = Path(__file__).parent / "data" / "bts_gait9"


def test_imported_bts_calibration_reprojects_vendor_3d_onto_the_real_blobs() -> None:
    """The vendor's labelled 3D, projected through the imported calibration, lands on the raw 2D blobs."""
    rig = load_rig(BTS / "calibration.json")
    assert rig.up_axis == "y" and len(rig) == 7
    det = np.load(BTS / "detections_2d.npz")
    xyz_mm = np.load(BTS / "tracks_3d.npz")["xyz"].astype(np.float64) * 1000.0  # file is metres
    lab = det["label_idx"] >= 0
    frame, cam, xy, label = det["frame"][lab], det["cam"][lab], det["xy"][lab], det["label_idx"][lab]
    errors = []
    for c, camera in enumerate(rig.cameras):
        sel = cam == c
        pts = xyz_mm[frame[sel], label[sel]]
        ok = np.all(np.isfinite(pts), axis=1)
        errors.append(np.linalg.norm(camera.project(pts[ok]) - xy[sel][ok], axis=1))
    err = np.concatenate(errors)
    assert err.size > 5_000
    assert np.median(err) <= 0.2
