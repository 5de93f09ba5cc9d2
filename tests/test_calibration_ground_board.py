"""Ground plane from the mock `lframe` scene, and the whole rig from board corners seen by several cameras."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import calibrate_board, read_board_csv
from calibration.ground import LFrameSpec, lframe_points, set_ground
from calibration.solve import transform_rig
from calibration.synthetic import compare_rigs, project_scene
from cli.main import main
from mvcap.errors import CalibrationError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D
from mvcap.presets import make_preset
from mvcap.rigfile import load_rig, save_rig
from mvcap.world import get_scene


def _shifted(rig: Rig) -> Rig:
    """The same cameras expressed in an arbitrary world (as a fresh wand calibration leaves them)."""
    R, _ = cv2.Rodrigues(np.array([0.3, -0.2, 1.1]))
    return transform_rig(rig, np.asarray(R), np.array([120.0, -3000.0, 450.0]))


def _assert_same_world(a: Rig, b: Rig, mm: float, deg: float) -> None:
    for ca, cb in zip(a.cameras, b.cameras, strict=True):
        assert np.linalg.norm(ca.center_mm - cb.center_mm) < mm
        rel = ca.R @ cb.R.T
        assert np.degrees(np.arccos(np.clip((np.trace(rel) - 1) / 2, -1, 1))) < deg


def test_ground_from_lframe_blobs_restores_floor_and_origin() -> None:
    truth = make_preset("paper")
    scene = get_scene("lframe:frames=30", seed=0)
    uv = project_scene(truth, scene.positions_mm, noise_px=0.1, seed=5)  # (F, C, 4, 2)
    rng = np.random.default_rng(0)
    framesets = [
        [Blobs2D(cam.id, f, 0, uv[f, ci][rng.permutation(4)]) for ci, cam in enumerate(truth.cameras)]
        for f in range(uv.shape[0])
    ]
    pts = lframe_points(_shifted(truth), framesets)
    assert pts.shape == (4, 3)
    grounded, summary = set_ground(_shifted(truth), pts, LFrameSpec())
    assert float(summary["lframe_fit_mm"]) < 2.0  # type: ignore[arg-type]
    _assert_same_world(grounded, truth, mm=3.0, deg=0.1)


def test_ground_command_with_a_points_file(tmp_path: Path) -> None:
    truth = make_preset("paper")
    save_rig(transform_rig(truth, np.eye(3), np.array([10.0, 20.0, 30.0])), tmp_path / "rig.json")
    shifted_pts = np.array(
        [[10.0, 20.0, 38.0], [610.0, 20.0, 38.0], [10.0, 420.0, 38.0]]
    )  # corner, long, short
    np.savetxt(tmp_path / "pts.csv", shifted_pts[::-1], delimiter=",")
    out = tmp_path / "grounded.json"
    code = main(
        [
            "calibrate",
            "ground",
            "--points",
            str(tmp_path / "pts.csv"),
            "--rig",
            str(tmp_path / "rig.json"),
            "--lframe",
            "long=600,short=400,mid=0,height=8",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    _assert_same_world(load_rig(out), truth, mm=1e-6, deg=1e-4)


def test_lframe_that_does_not_fit_is_refused() -> None:
    with pytest.raises(CalibrationError, match="do not match the L-frame"):
        set_ground(
            make_preset("paper"), np.array([[0.0, 0, 0], [900, 0, 0], [0, 100, 0]]), LFrameSpec(mid_mm=0)
        )


def _board_csv(path: Path, rig: Rig, drop_camera: int | None = None) -> None:
    """A 7×5-corner board of 100 mm squares at 40 seeded poses in the volume, seen by the cameras it faces."""
    rng = np.random.default_rng(7)
    grid = np.array([[x * 100.0, y * 100.0, 0.0] for y in range(5) for x in range(7)])
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["frame", "camera", "point_id", "x_px", "y_px", "board_x", "board_y", "board_z"])
        for f in range(40):
            az = rng.uniform(0, 2 * np.pi)
            R, _ = cv2.Rodrigues(np.array([rng.uniform(1.0, 1.6), 0.0, az]))
            centre = rng.uniform([-800, -800, 600], [800, 800, 1600])
            pts = (grid - grid.mean(axis=0)) @ R.T + centre
            normal = R[:, 2]
            for ci, cam in enumerate(rig.cameras):
                if ci == drop_camera:
                    continue
                facing = (cam.center_mm - centre) @ normal
                if abs(facing) < 0.3 * np.linalg.norm(cam.center_mm - centre):
                    continue
                uv = cam.project(pts) + rng.normal(0, 0.1, (len(pts), 2))
                if not np.all(cam.in_image(uv, 2)):
                    continue
                for pid, (p, q) in enumerate(zip(uv, grid, strict=True)):
                    w.writerow([f, cam.name, pid, *np.round(p, 4), *q])


@pytest.mark.slow
def test_board_calibration_recovers_the_ring(tmp_path: Path) -> None:
    truth = make_preset("ring")
    _board_csv(tmp_path / "obs.csv", truth)
    cal = calibrate_board(truth, read_board_csv(tmp_path / "obs.csv", truth))
    assert cal.report["reprojection_rms_px"] < 0.15
    assert set(cal.report["cameras"]) == set("abcdefgh")
    cmp = compare_rigs(cal.rig, truth, with_scale=False)
    assert cmp.position_err_mm.max() < 5.0
    assert cmp.angle_err_deg.max() < 0.1
    # The command writes the rig and a report with overall and per-camera RMS.
    save_rig(truth, tmp_path / "intr.json")
    code = main(
        [
            "calibrate",
            "board",
            "--observations",
            str(tmp_path / "obs.csv"),
            "--intrinsics",
            str(tmp_path / "intr.json"),
            "--out",
            str(tmp_path / "rig.json"),
            "--report",
            str(tmp_path / "r.json"),
        ]
    )
    assert code in (0, 1)
    assert load_rig(tmp_path / "rig.json").meta["calibration"]["method"] == "board"  # type: ignore[index]


def test_board_camera_with_no_shared_frame_is_named(tmp_path: Path) -> None:
    truth = make_preset("ring")
    _board_csv(tmp_path / "obs.csv", truth)
    obs = read_board_csv(tmp_path / "obs.csv", truth)
    # Camera d only saw frames nobody else saw: keep d's rows of frame 1000+ only.
    keep = obs.camera != 3
    from calibration.board import BoardObservations

    extra = obs.camera == 3
    moved = BoardObservations(
        np.r_[obs.frame[keep], obs.frame[extra] + 1000],
        np.r_[obs.camera[keep], obs.camera[extra]],
        np.r_[obs.point[keep], obs.point[extra]],
        np.r_[obs.uv_px[keep], obs.uv_px[extra]],
        obs.board_points,
    )
    with pytest.raises(CalibrationError, match="camera\\(s\\) d share no board frame"):
        calibrate_board(truth, moved)
