"""The Aravis driver against Aravis's own fake GenICam cameras (in-process `Fake_1`, and a GigE fake on 127.0.0.1)."""

from __future__ import annotations

import gc
import itertools
import os
from typing import Any

import numpy as np
import pytest

from drivers.aravis import AravisCamera, list_aravis_devices, load_aravis
from drivers.base import CameraDevice
from drivers.registry import open_camera
from mvcap.errors import ConfigError, DeviceNotFoundError, DeviceTimeoutError, DriverError
from mvcap.messages import Frame
from tests.waiting import wait_until

try:
    ARV: Any = load_aravis()
    _WHY = ""
except DeviceNotFoundError as err:  # gi or the Aravis typelib is missing on this machine
    ARV, _WHY = None, str(err)

# CI sets MVCAP_REQUIRE_ARAVIS=1 so that a broken install fails instead of skipping.
_SKIP = ARV is None and not os.environ.get("MVCAP_REQUIRE_ARAVIS")
pytestmark = [pytest.mark.aravis, pytest.mark.skipif(_SKIP, reason=f"Aravis not importable: {_WHY}")]

SETTINGS = {
    "width": 752,
    "height": 480,
    "pixel_format": "Mono8",
    "fps": 240.0,
    "exposure_us": 2000.0,
    "gain_db": 3.0,
}


def _grab(cam: CameraDevice, n: int) -> list[Frame]:
    return [cam.grab(timeout_s=2.0) for _ in range(n)]


def _check_stream(frames: list[Frame]) -> None:
    seqs = [f.driver_seq for f in frames]
    assert seqs == list(range(seqs[0], seqs[0] + len(frames)))
    for key in ("t_sensor_ns", "t_host_ns"):
        t = [getattr(f, key) for f in frames]
        assert all(b > a for a, b in itertools.pairwise(t)), key


def test_fake_camera_settings_and_frames() -> None:
    cam = open_camera("aravis://Fake_1", {**SETTINGS, "camera_id": 2, "buffer_count": 8})
    assert isinstance(cam, AravisCamera)
    assert isinstance(cam, CameraDevice)
    try:
        assert cam.info.image_size == (752, 480)
        assert cam.info.pixel_format == "Mono8"
        s = cam.info.settings
        assert s["exposure_us"] == pytest.approx(2000.0)
        assert s["gain_db"] == pytest.approx(3.0)
        assert s["fps"] == pytest.approx(240.0, rel=0.01)
        assert s["trigger_mode"] == "off"
        frames = _grab(cam, 60)
    finally:
        cam.close()
    _check_stream(frames)
    img = frames[-1].image
    assert img.shape == (480, 752) and img.dtype == np.uint8
    assert img.max() > img.min()  # Aravis's gradient test pattern, not an empty buffer
    assert all(f.camera_id == 2 and f.exposure_us == pytest.approx(2000.0) for f in frames)
    st = cam.stats()
    assert st["frames"] == 60 and st["bad_buffers"] == 0 and st["missing_frames"] == 0
    assert st["stream_n_completed_buffers"] >= 60


def test_frame_ids_keep_counting_across_the_16_bit_wrap() -> None:
    # The fake camera's frame ids start near 65535 and wrap to 1; the driver sequence must not jump.
    cam = open_camera("aravis://Fake_1", {"width": 64, "height": 48, "fps": 1000.0, "buffer_count": 4})
    assert isinstance(cam, AravisCamera)
    try:
        frames = _grab(cam, 200)
    finally:
        cam.close()
    _check_stream(frames)
    assert cam.stats()["missing_frames"] == 0


def test_two_cameras_at_once() -> None:
    cams = [open_camera("aravis://Fake_1", {**SETTINGS, "camera_id": i}) for i in range(2)]
    try:
        frames = [[c.grab(2.0) for c in cams] for _ in range(30)]
    finally:
        for c in cams:
            c.close()
    for i in range(2):
        _check_stream([fs[i] for fs in frames])
        assert {fs[i].camera_id for fs in frames} == {i}


def test_live_settings_and_trigger_mode() -> None:
    cam = open_camera("aravis://Fake_1", {"width": 64, "height": 48, "fps": 200.0})
    try:
        got = cam.apply_settings({"exposure_us": 1500.0, "gain_db": 1.0, "fps": 100.0})
        assert got["exposure_us"] == pytest.approx(1500.0)
        assert got["gain_db"] == pytest.approx(1.0)
        assert got["fps"] == pytest.approx(100.0, rel=0.01)
        got = cam.apply_settings({"trigger_mode": "on", "trigger_source": "Software"})
        assert got["trigger_mode"] == "on"
        assert got["trigger_source"] == "Software"
        # Aravis 0.8's Fake camera records TriggerMode/TriggerSource but keeps streaming (it does not gate
        # frames on a trigger), so only the GenICam node values can be checked here.
        assert cam.apply_settings({"trigger_mode": "off"})["trigger_mode"] == "off"
        with pytest.raises(ConfigError, match="width"):
            cam.apply_settings({"width": 32})
    finally:
        cam.close()


def test_fake_camera_closed_and_recreated() -> None:
    cam = open_camera("aravis://Fake_1", {"width": 64, "height": 48})
    cam.grab(2.0)
    cam.close()
    with pytest.raises(DriverError, match="closed"):
        cam.grab(0.1)
    cam = open_camera("aravis://Fake_1", {"width": 64, "height": 48})
    assert cam.grab(2.0).image.shape == (48, 64)
    cam.close()


@pytest.mark.slow  # closing an unplugged GigE camera waits ~12 s for Aravis's GVCP retries of AcquisitionStop
def test_gige_camera_that_disappears_times_out_and_can_be_reopened() -> None:
    fake = ARV.GvFakeCamera.new("127.0.0.1", "MVCAPTEST")
    wait_until(fake.is_running, 5.0, "the GigE fake camera running")
    url = "aravis://127.0.0.1"
    cam = open_camera(url, {"width": 64, "height": 48, "fps": 100.0, "buffer_count": 4})
    try:
        assert cam.grab(2.0).image.shape == (48, 64)
        del fake
        gc.collect()  # the GigE fake stops with its last reference: the "camera" is unplugged
        with pytest.raises(DeviceTimeoutError, match=r"127\.0\.0\.1.*no frame"):
            for _ in range(50):
                cam.grab(timeout_s=0.3)
    finally:
        cam.close()
    fake = ARV.GvFakeCamera.new("127.0.0.1", "MVCAPTEST")
    wait_until(fake.is_running, 5.0, "the GigE fake camera running")
    cam = open_camera(url, {"width": 64, "height": 48, "fps": 100.0, "buffer_count": 4})
    try:
        assert len(_grab(cam, 5)) == 5
    finally:
        cam.close()
        del fake


def test_unknown_device_and_bad_settings_are_clear() -> None:
    with pytest.raises(DeviceNotFoundError, match="list-devices"):
        open_camera("aravis://NoSuchCamera-123", {})
    with pytest.raises(ConfigError, match="names no device"):
        open_camera("aravis://", {})
    with pytest.raises(ConfigError, match="pixel_format"):
        open_camera("aravis://Fake_1", {"pixel_format": "RGB8"})
    with pytest.raises(DriverError, match="no Aravis backend"):
        open_camera("aravis://Fake_1", {"backend": "opencv"})


def test_list_devices_sees_the_fake() -> None:
    devices = list_aravis_devices(enable_fake=True)
    fake = [d for d in devices if d["id"] == "Fake_1"]
    assert fake and fake[0]["url"] == "aravis://Fake_1" and fake[0]["protocol"] == "Fake"
