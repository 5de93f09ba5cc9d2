"""Cameras read through OpenCV videoio: V4L2 devices (`v4l2:///dev/...`), video files (`file:///...`), and
Aravis cameras in OpenCV builds that have `CAP_ARAVIS`. One class, `OpenCVCamera`, serves all three.

Responsible for: opening the device with `cv2.VideoCapture(path, cv2.CAP_V4L2)` — or, for `file://`, the same
class with the FFMPEG backend, so recordings exercise exactly the code path of a live camera, or for
`aravis://` with `cv2.CAP_ARAVIS` (`open_opencv_aravis`); pixel format (FOURCC), size, frame rate and driver
buffers at open; exposure (V4L2 `exposure_absolute`, 100 µs units) and gain; external trigger through a named
vendor control (V4L2 has no standard one; `drivers.v4l2.set_v4l2_control`); grabbing with `grab()` +
`retrieve()`, taking `t_host_ns = time.monotonic_ns()` right after `grab()` and the driver's buffer timestamp
(`CAP_PROP_POS_MSEC`: the kernel buffer timestamp on V4L2, the presentation time of a file) as `t_sensor_ns`;
converting to 8-bit grey. Options: `drivers.config.OpenCVCameraConfig`; from the `CaptureContext` it takes the
frame rate and the camera index (as `Frame.camera_id`) unless the options set them.
NOT responsible for: threads, reconnection with backoff (`appliance.capture` re-opens after a `DriverError`),
frame-set assembly, colour, V4L2 features OpenCV does not expose (request/queue buffer sharing, events), or
finding an Aravis device's index (`drivers.aravis`).

Untested here: the live V4L2 path (this machine's kernel has no V4L2, see platform notes §3). The file path is.
"""

from __future__ import annotations

import contextlib
import logging
import time
from pathlib import Path
from typing import Any, Literal
from urllib.parse import unquote, urlsplit

import numpy as np
from numpy.typing import NDArray

from drivers.base import CameraInfo, CaptureContext, SettingRange
from drivers.config import (
    AravisCameraConfig,
    OpenCVCameraConfig,
    camera_setting_ranges,
    validate_options,
    with_context,
)
from drivers.v4l2 import list_v4l2_devices, set_v4l2_control
from mvcap.errors import ConfigError, DeviceNotFoundError, DeviceTimeoutError, DriverError
from mvcap.messages import Frame

log = logging.getLogger(__name__)

OpenCVBackend = Literal["v4l2", "file", "aravis"]


# ---- URLs and openers ------------------------------------------------------------------------------------


def path_from_url(url: str) -> str:
    """`v4l2:///dev/video0` → "/dev/video0"; `file:///tmp/a.avi` → "/tmp/a.avi"."""
    parts = urlsplit(url)
    if parts.scheme not in ("v4l2", "file"):
        raise ConfigError(f"camera URL {url!r} is not v4l2:// or file://")
    if parts.netloc not in ("", "localhost") or not parts.path.startswith("/"):
        raise ConfigError(
            f"camera URL {url!r} needs an absolute path after {parts.scheme}:// (three slashes), "
            f"e.g. {parts.scheme}:///dev/mvcap/cam-a"
        )
    return unquote(parts.path)


def open_camera(url: str, options: OpenCVCameraConfig, context: CaptureContext) -> OpenCVCamera:
    """Opener of `drivers.registry` for `v4l2://` and `file://`."""
    config = with_context(options, url, {"camera_id": context.camera_index, "fps": context.fps_hz})
    return OpenCVCamera.create(url, config)


def open_opencv_aravis(url: str, config: AravisCameraConfig, index: int) -> OpenCVCamera:
    """`aravis://` through OpenCV's CAP_ARAVIS (builds with Aravis only); `index` is Aravis's device order."""
    if config.trigger_mode == "on":
        raise ConfigError(f'{url}: OpenCV\'s Aravis backend cannot set trigger mode; use backend = "gi"')
    opencv_config = OpenCVCameraConfig(
        camera_id=config.camera_id,
        width=config.width,
        height=config.height,
        fps=config.fps,
        exposure_us=config.exposure_us,
        gain=config.gain_db,
        buffer_count=min(config.buffer_count, 64),
    )
    return OpenCVCamera.create(url, opencv_config, source=index, backend="aravis")


def list_v4l2_cameras() -> list[dict[str, str]]:
    """The V4L2 nodes OpenCV could open here (`drivers.registry.list_devices`)."""
    import cv2

    if not cv2.videoio_registry.hasBackend(cv2.CAP_V4L2):
        raise OSError("this OpenCV build has no V4L2 backend; install opencv-python-headless from PyPI")
    return list_v4l2_devices()


# ---- the camera --------------------------------------------------------------------------------------------


class OpenCVCamera:
    """An open `cv2.VideoCapture`. `create()` opens one; `__init__` takes an open capture (tests inject one).

    `backend` is "v4l2", "file" or "aravis"; it only changes which properties are meaningful.
    """

    def __init__(self, capture: Any, url: str, config: OpenCVCameraConfig, backend: OpenCVBackend) -> None:
        import cv2

        self._cv2 = cv2
        self._cap = capture
        self.config = config
        self.url = url
        self.backend = backend
        self._closed = False
        self._seq = -1
        self._last_ts_ns = -1
        self._loop_offset_ns = 0
        self._t0_ns = 0
        self._stats = {"frames": 0, "failures": 0, "loops": 0, "time_backwards": 0}
        fps = float(capture.get(cv2.CAP_PROP_FPS) or 0.0)
        self._period_ns = round(1e9 / (config.fps or fps or 30.0))
        self._trigger = "off"
        self._timeout_ms = config.read_timeout_ms
        self._unsupported: list[str] = []
        self._apply(config)
        self._info = self._make_info()

    @classmethod
    def create(
        cls,
        url: str,
        config: OpenCVCameraConfig,
        source: str | int | None = None,
        backend: OpenCVBackend | None = None,
    ) -> OpenCVCamera:
        """Open the device or file and apply the settings; release it again if that fails."""
        import cv2

        backend = backend or ("file" if url.startswith("file:") else "v4l2")
        target: str | int = path_from_url(url) if source is None else source
        if isinstance(target, str) and not Path(target).exists():
            what = "video file" if backend == "file" else "camera device"
            raise DeviceNotFoundError(
                url,
                f"{what} {target} does not exist; check the path (cameras: the udev rule, `mvcap list-devices`)",
            )
        api = {"v4l2": cv2.CAP_V4L2, "file": cv2.CAP_FFMPEG, "aravis": cv2.CAP_ARAVIS}[backend]
        cap = cv2.VideoCapture()
        try:
            opened = cap.open(target, api, _open_params(cv2, config, backend))
        except cv2.error as err:
            raise DriverError(url, f"OpenCV could not open it ({err})") from err
        if not opened:
            cap.release()
            raise DeviceNotFoundError(
                url,
                f"OpenCV ({backend}) cannot open {target}; is it a camera/video, is another program using it, "
                "and may this user read it (group video)?",
            )
        try:
            return cls(cap, url, config, backend)
        except Exception:
            cap.release()
            raise

    # ---- settings ----------------------------------------------------------------------------------------

    def _set(self, prop: int, name: str, value: float) -> None:
        if not self._cap.set(prop, value):
            self._unsupported.append(name)

    def _apply(self, config: OpenCVCameraConfig) -> None:
        cv2 = self._cv2
        if self.backend == "file":
            if config.trigger_mode:
                raise ConfigError(
                    f"{self.url}: a video file cannot be hardware-triggered; set trigger_mode = false"
                )
            self._unsupported += [n for n in ("exposure_us", "gain") if getattr(config, n) is not None]
            return
        self._set(cv2.CAP_PROP_READ_TIMEOUT_MSEC, "read_timeout_ms", config.read_timeout_ms)
        if config.exposure_us is not None:
            scale = 100.0 if self.backend == "v4l2" else 1.0  # V4L2 exposure_absolute counts 100 µs
            if self.backend == "v4l2":
                self._set(cv2.CAP_PROP_AUTO_EXPOSURE, "auto_exposure", 1)  # V4L2_EXPOSURE_MANUAL
            self._set(cv2.CAP_PROP_EXPOSURE, "exposure_us", config.exposure_us / scale)
        if config.gain is not None:
            self._set(cv2.CAP_PROP_GAIN, "gain", config.gain)
        if config.trigger_mode and self.backend == "v4l2":
            path = path_from_url(self.url)
            set_v4l2_control(path, config.trigger_control, config.trigger_value)
            self._trigger = f"vendor control {config.trigger_control}={config.trigger_value}"

    @property
    def setting_ranges(self) -> dict[str, SettingRange]:
        """The options' bounds of this backend (OpenCV's videoio reports no control limits); none for a file. No
        frame rate: OpenCV changes it only on a re-open."""
        return {k: r for k, r in camera_setting_ranges(self.backend).items() if k != "fps_hz"}

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Change exposure_us, gain, trigger_mode while open (size, fps and FOURCC need a re-open).

        `gain_db` (the appliance's camera setting) is accepted as `gain`: V4L2 gain has driver units, not dB.
        """
        settings = dict(settings)
        if "gain_db" in settings:
            settings["gain"] = settings.pop("gain_db")
        unknown = set(settings) - {"exposure_us", "gain", "trigger_mode", "trigger_control", "trigger_value"}
        if unknown:
            raise ConfigError(f"{self.url}: cannot change {sorted(unknown)} while open; re-open the camera")
        new = validate_options(OpenCVCameraConfig, self.url, self.config.model_dump() | settings)
        self._unsupported = []
        self._apply(new)
        self.config = new
        self._info = self._make_info()
        return self._info.settings

    def _make_info(self) -> CameraInfo:
        cv2 = self._cv2
        cap = self._cap
        fourcc = int(cap.get(cv2.CAP_PROP_FOURCC) or 0)
        fourcc_str = "".join(chr((fourcc >> (8 * i)) & 0xFF) for i in range(4)).strip("\0") or "?"
        settings: dict[str, Any] = {
            "backend": self.backend,
            "fps": 1e9 / self._period_ns,
            "fourcc": fourcc_str,
            "exposure_us": self.config.exposure_us,
            "gain": self.config.gain,
            "trigger": self._trigger
            if self._trigger != "off" or self.backend != "file"
            else "unsupported: a video file has no trigger input",
            "unsupported": sorted(set(self._unsupported)),
            "realtime": self.config.realtime if self.backend == "file" else True,
        }
        return CameraInfo(
            url=self.url,
            model=f"OpenCV {cap.getBackendName()}",
            serial=Path(path_from_url(self.url)).name if self.backend != "aravis" else self.url,
            image_size=(int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))),
            pixel_format="Mono8",
            hardware_trigger=self._trigger != "off",
            hardware_timestamps=self.backend != "file",
            settings=settings,
        )

    @property
    def info(self) -> CameraInfo:
        return self._info

    def stats(self) -> dict[str, int]:
        """frames, failures (grabs that returned nothing), loops (file restarts), time_backwards."""
        return dict(self._stats)

    # ---- grabbing ----------------------------------------------------------------------------------------

    def grab(self, timeout_s: float = 1.0) -> Frame:
        """Grab the next frame (for real-time files: wait for its due time on the monotonic clock).

        On V4L2 `timeout_s` becomes the driver's select() timeout (CAP_PROP_READ_TIMEOUT_MSEC).
        """
        if self._closed:
            raise DriverError(self.url, "camera is closed; open it again")
        if self.backend == "file" and self.config.realtime:
            self._pace(timeout_s)
        elif self.backend == "v4l2" and round(timeout_s * 1000) != self._timeout_ms:
            self._timeout_ms = round(timeout_s * 1000)
            self._cap.set(self._cv2.CAP_PROP_READ_TIMEOUT_MSEC, self._timeout_ms)
        ok = self._cap.grab()
        t_host_ns = time.monotonic_ns()
        if not ok:
            ok, t_host_ns = self._after_failed_grab()
        t_sensor_ns = self._sensor_ns()
        ok, image = self._cap.retrieve()
        if not ok or image is None:
            self._stats["failures"] += 1
            raise DriverError(self.url, "grabbed a frame that could not be decoded; check the pixel format")
        self._seq += 1
        self._stats["frames"] += 1
        return Frame(
            camera_id=self.config.camera_id or 0,
            driver_seq=self._seq,
            trigger_seq=-1,
            t_sensor_ns=t_sensor_ns,
            t_host_ns=t_host_ns,
            image=_to_grey(self._cv2, image),
            exposure_us=float(self.config.exposure_us) if self.config.exposure_us else float("nan"),
        )

    def _pace(self, timeout_s: float) -> None:
        now_ns = time.monotonic_ns()
        if self._seq < 0 or self._t0_ns == 0:
            self._t0_ns = now_ns
            return
        wait_ns = self._t0_ns + (self._seq + 1) * self._period_ns - now_ns
        if wait_ns > 0:
            time.sleep(min(wait_ns / 1e9, timeout_s))

    def _after_failed_grab(self) -> tuple[bool, int]:
        """End of file (loop or fail) or a camera that stopped delivering."""
        self._stats["failures"] += 1
        if self.backend != "file":
            raise DeviceTimeoutError(
                self.url,
                f"no frame (read timeout {self.config.read_timeout_ms} ms, or the camera was unplugged); check "
                "the cable and the trigger",
            )
        if not (self.config.loop and self._seq >= 0):
            raise DriverError(
                self.url, f"end of video file after {self._seq + 1} frames; set loop = true to replay"
            )
        self._stats["loops"] += 1
        self._loop_offset_ns = self._last_ts_ns + self._period_ns
        self._cap.set(self._cv2.CAP_PROP_POS_FRAMES, 0)
        ok = self._cap.grab()
        if not ok:
            raise DriverError(self.url, "video file cannot be rewound; set loop = false")
        return True, time.monotonic_ns()

    def _sensor_ns(self) -> int:
        pos_ms = float(self._cap.get(self._cv2.CAP_PROP_POS_MSEC))
        t_ns = round(pos_ms * 1e6) + self._loop_offset_ns
        if t_ns <= self._last_ts_ns:
            self._stats["time_backwards"] += 1
        self._last_ts_ns = t_ns
        return t_ns

    def close(self) -> None:
        """Release the capture. Idempotent."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._cap.release()

    def __enter__(self) -> OpenCVCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _open_params(cv2: Any, config: OpenCVCameraConfig, backend: str) -> list[int]:
    """Properties applied by `VideoCapture.open` before streaming starts (V4L2 and Aravis only)."""
    if backend == "file":
        return []
    params: list[int] = []
    if config.fourcc:
        params += [cv2.CAP_PROP_FOURCC, cv2.VideoWriter.fourcc(*config.fourcc)]
    for prop, value in (
        (cv2.CAP_PROP_FRAME_WIDTH, config.width),
        (cv2.CAP_PROP_FRAME_HEIGHT, config.height),
        (cv2.CAP_PROP_FPS, round(config.fps) if config.fps else None),
        (cv2.CAP_PROP_BUFFERSIZE, config.buffer_count),
    ):
        if value is not None:
            params += [prop, int(value)]
    return params


def _to_grey(cv2: Any, image: NDArray[Any]) -> NDArray[np.uint8]:
    if image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    out = np.ascontiguousarray(image, dtype=np.uint8)
    out.setflags(write=False)
    return out
