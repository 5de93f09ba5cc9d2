"""The calibration service (for the REST API) and the `mvcap calibrate wand` command, on mock wand blobs."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from appliance.calibration_service import CalibrationService
from calibration.synthetic import compare_rigs, perturb_rig, project_scene
from cli.main import main
from mvcap.errors import CalibrationError
from mvcap.geometry import Rig
from mvcap.messages import Blobs2D
from mvcap.presets import make_preset
from mvcap.rigfile import load_rig, save_rig
from mvcap.world import get_scene


@pytest.fixture(scope="module")
def truth() -> Rig:
    return make_preset("paper")


@pytest.fixture(scope="module")
def wand_uv(truth: Rig) -> np.ndarray:
    return project_scene(
        truth, get_scene("wand:frames=5000", seed=1).positions_mm[::20], noise_px=0.1, seed=2
    )


@pytest.mark.slow
def test_service_captures_solves_reports_and_applies(truth: Rig, wand_uv: np.ndarray) -> None:
    applied: list[Rig] = []
    service = CalibrationService(perturb_rig(truth, 50.0, 2.0, seed=3), on_apply=applied.append)
    with pytest.raises(CalibrationError, match="nothing to solve"):
        service.solve()
    service.start_capture()
    rng = np.random.default_rng(0)
    for f in range(wand_uv.shape[0]):
        blobs = [
            Blobs2D(cam.id, f, f * 8_333_333, wand_uv[f, ci][rng.permutation(3)])
            for ci, cam in enumerate(truth.cameras)
        ]
        service.add_frameset(blobs)
    status = service.stop_capture()
    assert status.state == "captured"
    assert status.framesets == wand_uv.shape[0]
    assert min(status.per_camera_wand_frames.values()) > 200
    service.add_frameset([])  # ignored once stopped
    status = service.solve()
    assert status.state in ("solving", "solved")
    assert service.wait(timeout_s=120)
    status = service.status()
    assert status.state == "solved", status
    assert status.fraction == 1.0
    report = service.report()
    assert report is not None
    rms = report["reprojection_rms_px"]
    assert isinstance(rms, float) and rms < 0.15
    applied_rig = service.apply()
    assert applied_rig.summary["method"] == "wand"
    assert len(applied) == 1
    assert compare_rigs(applied[0], truth).position_err_mm.max() < 1.5


@pytest.mark.slow
def test_wand_command_from_a_blob_table(
    tmp_path: Path, truth: Rig, wand_uv: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    f, c, k, _ = wand_uv.shape
    ok = np.isfinite(wand_uv[..., 0]).reshape(-1)
    frame = np.repeat(np.arange(f), c * k)[ok]
    cam = np.tile(np.repeat(np.arange(c), k), f)[ok]
    np.savez(tmp_path / "blobs.npz", frame=frame, cam=cam, xy=wand_uv.reshape(-1, 2)[ok])
    save_rig(perturb_rig(truth, 300.0, 10.0, seed=4), tmp_path / "intrinsics.json")  # poses must be ignored
    out, rep = tmp_path / "rig.json", tmp_path / "report.json"
    code = main(
        [
            "calibrate",
            "wand",
            "--blobs",
            str(tmp_path / "blobs.npz"),
            "--intrinsics",
            str(tmp_path / "intrinsics.json"),
            "--out",
            str(out),
            "--report",
            str(rep),
        ]
    )
    captured = capsys.readouterr()
    assert code == 0, captured.err
    assert "bundle adjustment: iteration" in captured.err  # progress on stderr
    assert "camera a: RMS" in captured.out
    report = json.loads(rep.read_text())
    assert report["reprojection_rms_px"] < 0.15
    assert set(report["cameras"]["a"]) >= {"rms_px", "points", "image_coverage", "status"}
    assert compare_rigs(load_rig(out), truth).position_err_mm.max() < 1.5


def test_wand_command_names_an_unlinked_camera(
    tmp_path: Path, truth: Rig, wand_uv: np.ndarray, capsys: pytest.CaptureFixture[str]
) -> None:
    uv = wand_uv.copy()
    uv[3:, 5] = np.nan
    f, c, k, _ = uv.shape
    ok = np.isfinite(uv[..., 0]).reshape(-1)
    np.savez(
        tmp_path / "blobs.npz",
        frame=np.repeat(np.arange(f), c * k)[ok],
        cam=np.tile(np.repeat(np.arange(c), k), f)[ok],
        xy=uv.reshape(-1, 2)[ok],
    )
    save_rig(truth, tmp_path / "intrinsics.json")
    code = main(
        [
            "calibrate",
            "wand",
            "--blobs",
            str(tmp_path / "blobs.npz"),
            "--intrinsics",
            str(tmp_path / "intrinsics.json"),
            "--out",
            str(tmp_path / "rig.json"),
        ]
    )
    assert code == 2
    assert "Wave the wand more in front of camera(s) f" in capsys.readouterr().err
