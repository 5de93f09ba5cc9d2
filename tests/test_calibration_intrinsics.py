"""Intrinsics and stereo on OpenCV's own stereo chessboard sample, against OpenCV's published reference."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.boards import BoardSpec, detect_corners
from cli.main import main
from mvcap.rigfile import load_rig

DATA = Path(__file__).parent / "data" / "calib" / "opencv_stereo_chessboard_9x6"
LEFT = sorted(str(p) for p in DATA.glob("left*.jpg"))
RIGHT = sorted(str(p) for p in DATA.glob("right*.jpg"))


def test_intrinsics_command_reproduces_opencv_reference(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "left.json"
    code = main(
        [
            "calibrate",
            "intrinsics",
            "--pattern",
            "chessboard",
            "--board",
            "9x6",
            "--square",
            "1",
            *LEFT,
            "--out",
            str(out),
            "--name",
            "left",
        ]
    )
    assert code == 0
    assert "RMS 0.19" in capsys.readouterr().out
    cam = json.loads(out.read_text())["cameras"][0]
    assert cam["image_size"] == [640, 480]
    assert abs(cam["rms_px"] - 0.196334638034) <= 0.01
    K = np.asarray(cam["K"])
    for got, want in (
        (K[0, 0], 532.80992189),
        (K[1, 1], 532.93346422),
        (K[0, 2], 342.4952186),
        (K[1, 2], 233.8879292),
    ):
        assert abs(got - want) < 1.0
    # The file is a rig file: `--intrinsics` reads it back.
    assert load_rig(out).cameras[0].name == "left"


def test_stereo_command_with_fixed_intrinsics(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    for side, images in (("left", LEFT), ("right", RIGHT)):
        assert (
            main(
                [
                    "calibrate",
                    "intrinsics",
                    "--board",
                    "9x6",
                    *images,
                    "--out",
                    str(tmp_path / f"{side}.json"),
                ]
            )
            == 0
        )
    out = tmp_path / "pair.json"
    code = main(
        [
            "calibrate",
            "stereo",
            "--board",
            "9x6",
            "--square",
            "1",
            "--left",
            *LEFT,
            "--right",
            *RIGHT,
            "--intrinsics",
            str(tmp_path / "left.json"),
            str(tmp_path / "right.json"),
            "--out",
            str(out),
        ]
    )
    assert code == 0
    rig = load_rig(out)
    summary = rig.meta["calibration"]["stereo"]  # type: ignore[index]
    assert summary["rms_px"] <= 0.22
    assert abs(np.linalg.norm(rig.cameras[1].t_mm) - 3.33) <= 0.05
    assert rig.pairs == ((0, 1),)


def test_board_not_found_is_reported_by_name(tmp_path: Path) -> None:
    code = main(["calibrate", "intrinsics", "--board", "8x6", *LEFT[:3], "--out", str(tmp_path / "x.json")])
    assert code == 2  # wrong size: no board anywhere → one-line error, exit 2


def test_charuco_board_is_detected() -> None:
    board = BoardSpec("charuco", (5, 7), 40.0, 30.0, "DICT_4X4_50")
    image = board.charuco_board().generateImage((500, 700), marginSize=20)
    H = np.array([[0.9, 0.1, 60.0], [-0.05, 0.95, 40.0], [1e-5, 5e-5, 1.0]])
    warped = cv2.warpPerspective(image, H, (700, 800), borderValue=255)
    found = detect_corners(np.asarray(warped, dtype=np.uint8), board)
    assert found is not None
    img_pts, obj_pts = found
    assert img_pts.shape[0] == 24  # 4 × 6 inner corners
    assert np.all(obj_pts[:, 2] == 0)
