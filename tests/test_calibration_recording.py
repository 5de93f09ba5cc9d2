"""The studio wand workflow end to end through the console command: record a wand wave with the mock
cameras (`mvcap simulate`, real rendering + detection + MCAP), `mvcap calibrate wand --recording`, then fuse
a walk with the calibrated rig."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from calibration.solve import transform_rig
from calibration.synthetic import compare_rigs, perturb_rig, umeyama
from mvcap.presets import make_preset
from mvcap.rigfile import load_rig, save_rig
from tests.cli import run_mvcap as _mvcap

pytestmark = pytest.mark.slow  # one wand recording simulated and solved for the whole module


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, subprocess.CompletedProcess[str]]:
    d = tmp_path_factory.mktemp("wand")
    truth = make_preset("paper")
    save_rig(truth, d / "intrinsics.json")
    save_rig(perturb_rig(truth, 50.0, 2.0, seed=3), d / "init.json")
    sim = _mvcap(
        "simulate", "--scene", "wand", "--rig", "paper", "--frames", "300", "--out", str(d / "wand.mcap")
    )
    assert sim.returncode == 0, sim.stderr
    done = _mvcap(
        "calibrate", "wand", "--recording", str(d / "wand.mcap"), "--intrinsics", str(d / "intrinsics.json"),
        "--init", str(d / "init.json"), "--out", str(d / "rig.json"), "--report", str(d / "report.json"),
    )  # fmt: skip
    assert done.returncode in (0, 1), done.stderr  # 1 = the report says "fail"; the rig is still written
    return d, done


def test_wand_recording_calibrates_the_paper_rig(calibrated: tuple[Path, Any]) -> None:
    d, done = calibrated
    report = json.loads((d / "report.json").read_text())
    assert report["reprojection_rms_px"] <= 0.15
    assert report["wand"]["length_sd_mm"] <= 0.3
    assert abs(report["wand"]["length_mean_mm"] - 500.0) < 0.5
    cmp = compare_rigs(load_rig(d / "rig.json"), make_preset("paper"))
    assert np.max(cmp.position_err_mm) < 1.0
    assert np.max(cmp.angle_err_deg) < 0.05
    assert "camera a" in done.stdout + done.stderr  # the per-camera report is printed


def test_fusion_with_the_calibrated_rig_is_within_10_percent_of_the_true_rig(
    calibrated: tuple[Path, Any],
) -> None:
    d, _ = calibrated
    truth = make_preset("paper")
    solved = load_rig(d / "rig.json")
    # Put the solved rig in the truth's world frame, as the ground-plane step would in a studio.
    _, R, t = umeyama(
        np.stack([c.center_mm for c in solved.cameras]), np.stack([c.center_mm for c in truth.cameras]), False
    )
    save_rig(transform_rig(solved, R, t), d / "aligned.json")
    save_rig(truth, d / "truth.json")
    walk = d / "walk.mcap"
    assert (
        _mvcap(
            "simulate", "--scene", "walk", "--rig", "paper", "--frames", "200", "--out", str(walk)
        ).returncode
        == 0
    )
    rmse = {}
    for name in ("truth", "aligned"):
        out = d / f"walk_{name}.mcap"
        proc = _mvcap(
            "process", "--detections", str(walk), "--calibration", str(d / f"{name}.json"), "--out", str(out)
        )
        assert proc.returncode == 0, proc.stderr
        ev = _mvcap("evaluate", str(out), "--truth", "scene:walk", "--json", str(d / f"{name}.json.eval"))
        assert ev.returncode == 0, ev.stderr
        rmse[name] = json.loads((d / f"{name}.json.eval").read_text())["rmse_mm"]
    assert rmse["aligned"] <= 1.10 * rmse["truth"], rmse


def test_thresholds_from_the_config_decide_pass_or_fail(calibrated: tuple[Path, Any]) -> None:
    d, _ = calibrated
    strict = d / "strict.toml"
    strict.write_text(
        "schema_version = 1\n[calibration.thresholds]\nrms_px_warn = 0.001\nrms_px_fail = 0.002\n"
    )
    done = _mvcap(
        "calibrate", "wand", "--recording", str(d / "wand.mcap"), "--intrinsics", str(d / "intrinsics.json"),
        "--init", str(d / "init.json"), "--out", str(d / "strict.json"), "--report", str(d / "strict-report.json"),
        "--config", str(strict),
    )  # fmt: skip
    assert done.returncode == 1, done.stderr  # the report fails: exit 1, the rig is still written
    assert json.loads((d / "strict-report.json").read_text())["status"] == "fail"
    assert (d / "strict.json").exists()
    bad = d / "bad.toml"
    bad.write_text("schema_version = 1\n[calibration.thresholds]\nrms_px_fail = -1\n")
    refused = _mvcap("calibrate", "wand", "--recording", str(d / "wand.mcap"), "--intrinsics",
                     str(d / "intrinsics.json"), "--out", str(d / "x.json"), "--config", str(bad))  # fmt: skip
    assert refused.returncode == 2
    assert "bad.toml" in refused.stderr and "rms_px_fail" in refused.stderr
