"""The studio wand workflow end to end through the console command: record a wand wave with the mock
cameras (`mvcap simulate`, real rendering + detection + MCAP), then `mvcap calibrate wand --recording`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from calibration.synthetic import compare_rigs, perturb_rig
from mvcap.presets import make_preset
from mvcap.rigfile import load_rig, save_rig

MVCAP = str(Path(sys.executable).with_name("mvcap"))


def test_wand_recording_calibrates_the_paper_rig(tmp_path: Path) -> None:
    truth = make_preset("paper")
    save_rig(truth, tmp_path / "intrinsics.json")
    save_rig(perturb_rig(truth, 50.0, 2.0, seed=3), tmp_path / "init.json")
    rec = tmp_path / "wand.mcap"
    subprocess.run(
        [MVCAP, "simulate", "--scene", "wand", "--rig", "paper", "--frames", "300", "--out", str(rec)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    done = subprocess.run(
        [
            MVCAP,
            "calibrate",
            "wand",
            "--recording",
            str(rec),
            "--intrinsics",
            str(tmp_path / "intrinsics.json"),
            "--init",
            str(tmp_path / "init.json"),
            "--out",
            str(tmp_path / "rig.json"),
            "--report",
            str(tmp_path / "report.json"),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode in (0, 1), done.stderr  # 1 = the report says "fail"; the rig is still written
    report = json.loads((tmp_path / "report.json").read_text())
    assert report["reprojection_rms_px"] <= 0.15
    assert report["wand"]["length_sd_mm"] <= 0.3
    assert abs(report["wand"]["length_mean_mm"] - 500.0) < 0.5
    cmp = compare_rigs(load_rig(tmp_path / "rig.json"), truth)
    assert np.max(cmp.position_err_mm) < 1.0
    assert np.max(cmp.angle_err_deg) < 0.05
    assert "camera a" in done.stdout + done.stderr  # the per-camera report is printed
