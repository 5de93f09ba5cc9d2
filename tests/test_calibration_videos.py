"""Calibration from real ChArUco board videos (caliscope's four-webcam session, `tests/data/caliscope_charuco_4cam`):
detection counts, board files, awkward frames, and `mvcap calibrate videos` end to end against caliscope's own
rig on the same detections, scored by `calibration.scoring`."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibration.board import read_board_csv
from calibration.boards import BoardSpec
from calibration.charuco import (
    BoardDetector,
    BoardTarget,
    CameraDetections,
    board_observations,
    detect_source,
    find_sources,
    load_board_file,
    read_timestamps,
)
from calibration.scoring import load_caliscope_rig, score_rig
from mvcap.rigfile import load_rig
from tests.cli import run_mvcap

ROOT = Path(__file__).parents[1]
DATA = Path(__file__).parent / "data" / "caliscope_charuco_4cam"
VIDEOS = DATA / "extrinsic"
BOARD = DATA / "charuco.toml"
# OpenCV 5.1's CharucoDetector on the inverted frames (tests/data/README.md): frames with 4+ corners, corners.
README_FRAMES = [46, 33, 44, 45]
README_CORNERS = [542, 345, 517, 510]


def _mvcap(*args: str) -> subprocess.CompletedProcess[str]:
    """`mvcap ARGS`: the console script once this tree has the `cli` package, else `python -m appliance` (the
    branch this test was written on, where the console script of the shared environment is another tree's)."""
    if (ROOT / "cli" / "__main__.py").exists():
        return run_mvcap(*args)
    cmd = [sys.executable, "-m", "appliance", *args]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, check=False, cwd=ROOT)


@pytest.fixture(scope="module")
def target() -> BoardTarget:
    return load_board_file(BOARD)


@pytest.fixture(scope="module")
def detections(target: BoardTarget) -> list[CameraDetections]:
    return [detect_source(s, target) for s in find_sources(VIDEOS)]


def test_caliscope_board_file_is_read(target: BoardTarget, tmp_path: Path) -> None:
    assert target.spec.pattern == "charuco"
    assert target.spec.size == (4, 5)
    assert target.spec.square == pytest.approx(54.0)
    assert target.spec.marker_size == pytest.approx(40.5)
    assert target.spec.dictionary == "DICT_4X4_1000"
    assert target.inverted
    assert target.points_mm.shape == (12, 3)
    # mvcap's own board file says the same.
    ours = tmp_path / "board.json"
    ours.write_text(json.dumps(target.to_dict()))
    again = load_board_file(ours)
    assert again.spec == target.spec and again.inverted


def test_detection_counts_match_the_readme(detections: list[CameraDetections]) -> None:
    assert [d.source.name for d in detections] == ["cam_0", "cam_1", "cam_2", "cam_3"]
    assert [d.frames_total for d in detections] == [111] * 4
    assert [d.board_frames for d in detections] == README_FRAMES
    assert [int(d.ids.size) for d in detections] == README_CORNERS
    summary = detections[0].summary()
    assert summary["corners"] == README_CORNERS[0]
    assert sum(map(sum, summary["coverage_map"])) == README_CORNERS[0]
    assert 0.0 < summary["image_coverage"] < 1.0


def test_inverted_partial_and_empty_frames(target: BoardTarget) -> None:
    """A white-on-black board is found only when the target says so; half a board gives its own corners (with
    their true ids); a frame without a board gives nothing."""
    board = target.spec.charuco_board()
    image = np.asarray(board.generateImage((400, 500), marginSize=40), dtype=np.uint8)
    inverted = 255 - image
    on_inverted = BoardDetector(target).detect(inverted)
    assert on_inverted is not None and on_inverted[0].size == 12
    plain = BoardDetector(BoardTarget(target.spec, inverted=False))
    assert plain.detect(inverted) is None
    full = plain.detect(image)
    assert full is not None and full[0].size == 12
    np.testing.assert_allclose(on_inverted[1], full[1], atol=0.05)
    top = inverted.copy()
    top[300:] = 0  # the inverted board's background: the lower half of the board (corners at y 290+) is gone
    partial = BoardDetector(target).detect(top)
    assert partial is not None and 4 <= partial[0].size < 12
    ids, uv = partial
    assert ids.tolist() == [0, 1, 2, 3, 4, 5] and np.all(uv[:, 1] < 300)
    same = {int(i): p for i, p in zip(full[0], full[1], strict=True)}
    np.testing.assert_allclose(uv, [same[int(i)] for i in ids], atol=0.05)
    assert BoardDetector(target).detect(np.full((500, 400), 128, np.uint8)) is None
    assert BoardDetector(target).detect(np.zeros((500, 400), np.uint8)) is None


def test_caliscope_rig_scored_on_the_same_detections(
    detections: list[CameraDetections], target: BoardTarget
) -> None:
    """The scorer on caliscope's own rig: every corner seen twice or more is used; the figures are the
    baseline of docs/calibration.md."""
    obs = board_observations(detections, target, read_timestamps(VIDEOS / "timestamps.csv"))
    caliscope = load_caliscope_rig(DATA / "camera_array.toml")
    assert [c.name for c in caliscope.cameras] == ["cam_0", "cam_1", "cam_2", "cam_3"]
    score = score_rig(caliscope, obs)
    assert score["observations"] == 1894
    assert score["corner_pairs"] == 2925
    assert 1.2 < score["reprojection_rms_px"] < 1.5
    assert 0.8 < score["board_geometry_rms_mm"] < 1.1


def _score(rig_path: Path, obs_csv: Path) -> tuple[dict[str, float], dict[str, float]]:
    """(our rig's score, caliscope's) on the observations the command wrote."""
    ours = load_rig(rig_path)
    obs = read_board_csv(obs_csv, ours)
    return score_rig(ours, obs), score_rig(load_caliscope_rig(DATA / "camera_array.toml"), obs)


@pytest.mark.slow
def test_videos_command_beats_caliscope_and_repeats(tmp_path: Path) -> None:
    """`mvcap calibrate videos` on the four videos, as the issue writes the command (no options): a rig
    `load_rig` reads, ≥ 10 % better than caliscope's on both figures, progress per camera, and the same rig again
    on a second run."""
    runs = []
    for n in range(2):
        out, report, obs = tmp_path / f"rig{n}.json", tmp_path / f"report{n}.json", tmp_path / f"obs{n}.csv"
        r = _mvcap(
            "calibrate", "videos", "--board", str(BOARD), "--videos", str(VIDEOS),
            "--out", str(out), "--report", str(report), "--observations", str(obs),
        )  # fmt: skip
        assert r.returncode in (0, 1), r.stderr  # 1: the report fails its mocap limits (see the report)
        for cam in ("cam_0", "cam_1", "cam_2", "cam_3"):
            assert f"{cam}: board in" in r.stderr
        runs.append((out, report, obs))
    (out, report, obs), (out2, _, _) = runs
    assert out.read_text() == out2.read_text()
    ours, caliscope = _score(out, obs)
    assert ours["observations"] == caliscope["observations"] == 1894
    assert ours["reprojection_rms_px"] <= 0.9 * caliscope["reprojection_rms_px"]
    assert ours["board_geometry_rms_mm"] <= 0.9 * caliscope["board_geometry_rms_mm"]
    rep = json.loads(report.read_text())
    assert rep["score"]["reprojection_rms_px"] == pytest.approx(ours["reprojection_rms_px"])
    assert set(rep["intrinsics"]) == {"cam_0", "cam_1", "cam_2", "cam_3"}
    assert all("wand" not in c["message"] for c in rep["checks"])


def test_bad_board_file_and_missing_videos_give_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "board.toml"
    bad.write_text('columns = 4\nrows = 5\ndictionary = "DICT_NOPE"\nsquare_size_override_cm = 5.4\n')
    cases = [
        (["--board", str(bad), "--videos", str(VIDEOS)], str(bad)),
        (["--board", str(tmp_path / "none.toml"), "--videos", str(VIDEOS)], "none.toml"),
        (["--board", str(BOARD), "--videos", str(tmp_path / "no_videos")], "no_videos"),
    ]
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "cam_0.mp4").write_text("not a video")
    cases.append((["--board", str(BOARD), "--videos", str(broken)], str(broken / "cam_0.mp4")))
    for args, named in cases:
        r = _mvcap("calibrate", "videos", *args, "--out", str(tmp_path / "rig.json"))
        assert r.returncode == 2, (args, r.stdout, r.stderr)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith("[")]
        assert len(lines) == 1 and named in lines[0], (args, r.stderr)
        assert "Traceback" not in r.stderr


def test_image_folders_work_like_videos(tmp_path: Path, target: BoardTarget) -> None:
    """A folder of images per camera is a camera too (frame = position in name order)."""
    cam = tmp_path / "cams" / "left_1"
    cam.mkdir(parents=True)
    cap = cv2.VideoCapture(str(VIDEOS / "cam_0.mp4"))
    for i in range(100):
        ok, frame = cap.read()
        assert ok
        if i >= 90:  # cam_0 sees the board from its frame 65 on
            cv2.imwrite(str(cam / f"frame_{i:03d}.png"), frame)
    cap.release()
    (source,) = find_sources(tmp_path / "cams")
    assert (source.name, source.camera_id) == ("left_1", 1)
    det = detect_source(source, target)
    assert det.frames_total == 10 and det.board_frames >= 5
    spec = BoardSpec("charuco", (4, 5), 54.0, 40.5, "DICT_4X4_1000")
    assert target.spec == spec


def test_chessboard_target_and_board_advice(tmp_path: Path) -> None:
    """A chessboard target from mvcap's board file is found (all corners, in order), and the quality report of
    a board solve names the board in its advice, not a wand."""
    from calibration.report import quality_report
    from mvcap.geometry import Camera, Rig, look_at

    spec = {"pattern": "chessboard", "columns": 4, "rows": 3, "square_mm": 30.0}
    path = tmp_path / "board.json"
    path.write_text(json.dumps(spec))
    target = load_board_file(path)
    assert target.spec.size == (4, 3) and not target.inverted
    image = np.full((300, 360), 255, np.uint8)
    for r in range(4):
        for c in range(5):
            if (r + c) % 2 == 0:
                image[60 + 40 * r : 100 + 40 * r, 80 + 40 * c : 120 + 40 * c] = 0
    found = BoardDetector(target).detect(image)
    assert found is not None
    ids, uv = found
    assert ids.tolist() == list(range(12))
    assert {round(float(x)) for x in uv[:, 0]} == {120, 160, 200, 240}
    assert {round(float(y)) for y in uv[:, 1]} == {100, 140, 180}
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    poses = [
        look_at(np.array([x, -2000.0, 500.0]), np.array([0.0, 0.0, 500.0]), np.array([0.0, 0, 1]))
        for x in (-500.0, 500.0)
    ]
    cams = tuple(Camera(f"c{i}", i, (640, 480), K, np.zeros(0), R, t) for i, (R, t) in enumerate(poses))
    points = np.array(
        [[0.0, 0, 500], [30, 0, 500], [0, 0, 530], [30, 0, 530]]
    )  # a small board near the centre
    uv_obs = np.stack([cam.project(points) for cam in cams])[None]  # (1, 2, 4, 2)
    report = quality_report(Rig(cams), uv_obs, np.zeros_like(uv_obs))
    messages = " ".join(c["message"] for c in report["checks"])
    assert "the board covered" in messages and "show the board more to camera c0" in messages
    assert "wand" not in messages
