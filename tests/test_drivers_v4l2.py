"""The OpenCV camera driver on a real video file written with cv2.VideoWriter: the same class as live V4L2."""

from __future__ import annotations

import itertools
import os
import pty
from pathlib import Path

import cv2
import numpy as np
import pytest

from drivers.base import CameraDevice
from drivers.opencv import OpenCVCamera, path_from_url
from drivers.registry import open_camera
from drivers.v4l2 import control_var_name, set_v4l2_control
from mvcap.errors import ConfigError, DeviceNotFoundError, DriverError
from mvcap.messages import Frame

W, H, N_FRAMES, FPS = 320, 240, 24, 60.0


def _blob_xy(i: int) -> list[tuple[int, int]]:
    """Two markers moving right, one standing still, per frame i."""
    return [(40 + 6 * i, 60), (40 + 6 * i, 180), (280, 120)]


def write_video(path: Path, n_frames: int = N_FRAMES) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter.fourcc(*"MJPG"), FPS, (W, H), isColor=False)
    assert writer.isOpened()
    for i in range(n_frames):
        img = np.full((H, W), 8, np.uint8)
        for x, y in _blob_xy(i):
            cv2.circle(img, (x, y), 5, 250, -1)
        writer.write(img)
    writer.release()
    return path


@pytest.fixture
def video(tmp_path: Path) -> Path:
    return write_video(tmp_path / "markers.avi")


def _grab_all(cam: CameraDevice, limit: int = 1000) -> list[Frame]:
    frames = []
    with pytest.raises(DriverError, match="end of video file"):
        for _ in range(limit):
            frames.append(cam.grab())
    return frames


def _bright_centroids(img: np.ndarray) -> np.ndarray:
    _, binary = cv2.threshold(img, 128, 255, cv2.THRESH_BINARY)
    _n, _, stats, centroids = cv2.connectedComponentsWithStats(binary)
    return centroids[1:][stats[1:, cv2.CC_STAT_AREA] >= 20]


def test_file_reads_back_every_frame_in_order_with_monotonic_times(video: Path) -> None:
    cam = open_camera(f"file://{video}", {"realtime": False, "camera_id": 3})
    assert isinstance(cam, OpenCVCamera)
    assert isinstance(cam, CameraDevice)
    assert cam.info.image_size == (W, H)
    frames = _grab_all(cam)
    cam.close()
    assert len(frames) == N_FRAMES
    assert [f.driver_seq for f in frames] == list(range(N_FRAMES))
    assert all(f.camera_id == 3 and f.trigger_seq == -1 for f in frames)
    sensor = [f.t_sensor_ns for f in frames]
    assert sensor[0] == 0
    assert all(b - a == pytest.approx(1e9 / FPS, abs=1e3) for a, b in itertools.pairwise(sensor))
    host = [f.t_host_ns for f in frames]
    assert all(b > a for a, b in itertools.pairwise(host))
    assert cam.stats()["time_backwards"] == 0


def test_marker_content_survives_the_codec(video: Path) -> None:
    cam = open_camera(f"file://{video}", {"realtime": False})
    frames = _grab_all(cam)
    cam.close()
    for i, f in enumerate(frames):
        assert f.image.dtype == np.uint8 and f.image.shape == (H, W)
        assert not f.image.flags.writeable
        assert 5 < f.image.mean() < 20  # dark background
        found = _bright_centroids(f.image)
        assert len(found) == 3
        truth = np.array(_blob_xy(i), float)
        d = np.linalg.norm(found[:, None, :] - truth[None, :, :], axis=2).min(axis=0)
        assert d.max() < 1.0  # sub-pixel after MJPG


def test_realtime_playback_paces_and_loop_keeps_time_increasing(video: Path) -> None:
    cam = open_camera(f"file://{video}", {"realtime": True, "loop": True, "fps": 240.0})
    assert isinstance(cam, OpenCVCamera)
    frames = [cam.grab() for _ in range(N_FRAMES + 10)]
    cam.close()
    assert cam.stats()["loops"] == 1
    assert [f.driver_seq for f in frames] == list(range(N_FRAMES + 10))
    sensor = [f.t_sensor_ns for f in frames]
    assert all(b > a for a, b in itertools.pairwise(sensor))
    assert cam.info.settings["fps"] == pytest.approx(240.0)


def test_file_that_disappears_and_comes_back(tmp_path: Path) -> None:
    path = write_video(tmp_path / "cam.avi", n_frames=5)
    url = f"file://{path}"
    cam = open_camera(url, {"realtime": False})
    assert len(_grab_all(cam)) == 5
    cam.close()
    cam.close()  # idempotent
    with pytest.raises(DriverError, match="closed"):
        cam.grab()
    path.unlink()
    with pytest.raises(DeviceNotFoundError, match="does not exist"):
        open_camera(url, {"realtime": False})
    write_video(path, n_frames=7)
    cam = open_camera(url, {"realtime": False})
    assert len(_grab_all(cam)) == 7
    cam.close()


def test_not_a_video_gives_a_clear_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.avi"
    junk.write_bytes(b"this is not a video" * 100)
    with pytest.raises(DeviceNotFoundError, match="cannot open"):
        open_camera(f"file://{junk}", {})


def test_file_cannot_be_triggered(video: Path) -> None:
    with pytest.raises(ConfigError, match="trigger"):
        open_camera(f"file://{video}", {"trigger_mode": True})
    cam = open_camera(f"file://{video}", {})
    assert "unsupported" in cam.info.settings["trigger"]
    assert cam.info.hardware_trigger is False
    cam.close()


def test_missing_v4l2_device_names_the_device() -> None:
    with pytest.raises(DeviceNotFoundError, match=r"/dev/mvcap/no-such-cam.*does not exist"):
        open_camera("v4l2:///dev/mvcap/no-such-cam", {})


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("v4l2://dev/video0", "three slashes"),
        ("nonsense", "no scheme"),
        ("rtsp://cam/1", "unknown scheme 'rtsp'"),
    ],
)
def test_bad_urls(url: str, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        open_camera(url, {})


def test_bad_options_name_the_field(video: Path) -> None:
    with pytest.raises(ConfigError, match="exposure_us"):
        open_camera(f"file://{video}", {"exposure_us": -1})
    with pytest.raises(ConfigError, match="colour"):
        open_camera(f"file://{video}", {"colour": True})


def test_path_and_control_names() -> None:
    assert (
        path_from_url("v4l2:///dev/v4l/by-id/usb-X%20Y-video-index0") == "/dev/v4l/by-id/usb-X Y-video-index0"
    )
    assert control_var_name("Exposure, Auto") == "exposure_auto"
    assert control_var_name("Trigger Mode") == "trigger_mode"


def test_control_ioctl_on_a_non_v4l2_device_fails_clearly() -> None:
    master, slave = pty.openpty()
    try:
        with pytest.raises(DriverError, match="not a V4L2 device"):
            set_v4l2_control(os.ttyname(slave), "trigger_mode", 1)
    finally:
        os.close(master)
        os.close(slave)


def test_camera_settings_on_a_file_are_reported_unsupported(video: Path) -> None:
    cam = open_camera(f"file://{video}", {"realtime": False})
    got = cam.apply_settings({"exposure_us": 2000.0, "gain_db": 3.0})
    assert got["unsupported"] == ["exposure_us", "gain"]
    with pytest.raises(ConfigError, match="fourcc"):
        cam.apply_settings({"fourcc": "GREY"})
    assert cam.grab().driver_seq == 0
    cam.close()
