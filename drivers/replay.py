"""The replay camera: frames held in memory, handed over at the trigger rate, as a real camera hands over its
DMA buffers. No rendering, decoding or copying on the grab path.

Responsible for: loading a camera's frames once, when it opens (`replay://mock/<preset>/<camera>`: the mock
camera of `drivers.mock` renders `frames` frames of its scene at the capture's rate;
`replay:///path/folder`: a folder of 8-bit images, e.g. one camera's folder of `mvcap render`'s
`OUT/<camera name>/`, read in name order), and, as `ReplayCamera`, the `drivers.base.CameraDevice` contract:
frame k is the held frame `k` (looped back and forth, or wrapped), on one trigger schedule per frame rate shared
by every replay camera of the process (and across processes through `CaptureContext.trigger_epoch_ns`), driver
sequence, trigger sequence and monotonic timestamps; a consumer more than `MAX_LAG_FRAMES` behind loses the
oldest frames (counted), as a camera's buffer ring overruns. The served image is the held array itself,
read-only (zero copy).

NOT responsible for: what the frames show (`drivers.mock` renders them, `mvcap render` writes folders), blob
detection, threads or queues (`appliance`). An MCAP take holds blobs, not images, so it cannot be replayed
through a camera (`mvcap process` retracks a take's blobs offline).

Options are `drivers.config.ReplayCameraConfig` fields; frame rate, scene, seed and trigger epoch default to the
`CaptureContext`'s. Its sync source is "software-schedule" (`drivers.registry`).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any
from urllib.parse import unquote, urlsplit

import numpy as np
from numpy.typing import NDArray

from drivers.base import CameraInfo, CaptureContext, SettingRange, trigger_set_rate
from drivers.config import MockCameraConfig, ReplayCameraConfig, with_capture_context, with_context
from drivers.schedule import TriggerSchedule
from mvcap.errors import ConfigError, DeviceNotFoundError, DriverError, MvcapError
from mvcap.geometry import Rig
from mvcap.messages import Frame

ImageU8 = NDArray[np.uint8]

DEFAULT_FPS = 240.0  # without a capture's rate or an `fps` option
MAX_LAG_FRAMES = 4  # the camera's buffer ring: a consumer further behind loses the oldest frames
IMAGE_SUFFIXES = (".png", ".pgm", ".bmp", ".tif", ".tiff", ".jpg", ".jpeg")
MOCK_SOURCE = "mock"
DEFAULT_SCENE = "walk"


def held_index(k: int, n_frames: int, loop: str) -> int:
    """Which of `n_frames` held frames trigger k shows: 0, 1, …, n−1, n−2, …, 1, 0, 1, … (`pingpong`) or
    0, …, n−1, 0, … (`wrap`)."""
    if loop == "wrap" or n_frames < 2:
        return k % n_frames
    period = 2 * n_frames - 2
    j = k % period
    return j if j < n_frames else period - j


class ReplayCamera:
    """A `CameraDevice` serving frames held in memory. `open_camera(url, options, context)` builds one."""

    def __init__(
        self,
        url: str,
        frames: tuple[ImageU8, ...],
        camera_id: int,
        config: ReplayCameraConfig,
        serial: str,
        exposure_us: float = float("nan"),
    ) -> None:
        if not frames:
            raise DeviceNotFoundError(url, "no frames to replay")
        for f in frames:
            f.setflags(write=False)
        self._url = url
        self.frames = frames
        self._camera_id = camera_id
        self._config = config
        self._serial = serial
        self._exposure_us = exposure_us
        self._fps = config.fps or DEFAULT_FPS
        self._schedule = TriggerSchedule.for_fps(self._fps, config.trigger_epoch_ns)
        self._next_k: int | None = None
        self._driver_seq = 0
        self._closed = False
        self.frames_delivered = 0
        self.frames_dropped = 0

    @property
    def info(self) -> CameraInfo:
        h, w = self.frames[0].shape
        return CameraInfo(
            url=self._url,
            model="mvcap replay camera",
            serial=self._serial,
            image_size=(int(w), int(h)),
            hardware_trigger=True,
            hardware_timestamps=True,
            settings=self._settings(),
        )

    @property
    def setting_ranges(self) -> dict[str, SettingRange]:
        """Held frames have neither exposure nor gain to change; the frame rate is the trigger's."""
        why = "a replay camera serves its frames on the rig's software trigger schedule ([capture] fps_hz)"
        return {"fps_hz": trigger_set_rate(self._fps, why)}

    def _settings(self) -> dict[str, Any]:
        return {"fps": self._fps, "frames": len(self.frames), "loop": self._config.loop}

    def _wait_for(self, k: int, timeout_s: float) -> int:
        """Block until trigger k; return k or, if the consumer fell behind the buffer ring, the newest frame."""
        got = self._schedule.wait_for(k, timeout_s, self._url, self._fps, max_lag=MAX_LAG_FRAMES)
        self.frames_dropped += got - k
        return got

    def grab(self, timeout_s: float = 1.0) -> Frame:
        if self._closed:
            raise DriverError(self._url, "camera is closed; open it again")
        realtime = self._config.realtime
        if self._next_k is None:
            k = self._schedule.next_index(time.monotonic_ns()) if realtime else 0
        else:
            k = self._next_k
        if realtime:
            k = self._wait_for(k, timeout_s)
        self._next_k = k + 1
        image = self.frames[held_index(k, len(self.frames), self._config.loop)]
        frame = Frame(
            camera_id=self._camera_id,
            driver_seq=self._driver_seq,
            trigger_seq=k,
            t_sensor_ns=self._schedule.t_ns(k),
            t_host_ns=time.monotonic_ns(),
            image=image,
            exposure_us=self._exposure_us,
        )
        self._driver_seq += 1
        self.frames_delivered += 1
        return frame

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Held frames take no settings: an empty request is answered with the settings, any other refused."""
        if settings:
            raise ConfigError(
                f"{self._url}: a replay camera takes no settings ({sorted(settings)}); its frames are fixed"
            )
        return self._settings()

    def close(self) -> None:
        self._closed = True


# -- loading -------------------------------------------------------------------------------------------------
def _source(url: str) -> tuple[str, str]:
    """`replay://mock/paper/0` → ("mock", "paper/0"); `replay://mock//x/rig.json/2` → ("mock", "/x/rig.json/2");
    `replay:///data/c0` → ("folder", "/data/c0"); `replay://frames/c0` → ("folder", "frames/c0")."""
    parts = urlsplit(url)
    if parts.scheme != "replay":
        raise ConfigError(f"camera URL {url!r} is not a replay:// URL")
    if parts.query or parts.fragment:
        raise ConfigError(
            f"camera URL {url!r}: no query here; set frames, scene, ... in the camera's options"
        )
    if parts.netloc == MOCK_SOURCE:
        rest = parts.path[1:] if parts.path.startswith("/") else parts.path
        if not rest:
            raise ConfigError(f"camera URL {url!r}: expected replay://mock/<preset>/<camera>")
        return MOCK_SOURCE, rest
    path = unquote(parts.netloc + parts.path)
    if not path:
        raise ConfigError(
            f"camera URL {url!r}: expected replay:///path/to/folder or replay://mock/<preset>/<camera>"
        )
    return "folder", path


def _camera_index(url: str, rig: Rig, camera: str) -> int:
    """The rig camera a URL names, by index or by name."""
    for i, cam in enumerate(rig.cameras):
        if camera == str(i) or camera == cam.name:
            return i
    names = ", ".join(c.name for c in rig.cameras)
    raise ConfigError(
        f"camera URL {url!r}: rig {rig.name} has no camera {camera!r} (0..{len(rig) - 1} or {names})"
    )


def _from_mock(url: str, rest: str, config: ReplayCameraConfig) -> ReplayCamera:
    """Render `config.frames` frames of the mock camera `<rig>/<camera>` at the replay's rate (scene frame
    `start_frame + round(k · scene rate / fps)`, as `drivers.mock` shows at trigger k), with the mock's default
    noise. Only the scene frames held are projected (the mock's `prepare` would do the whole scene)."""
    from drivers.mock import MockRenderer
    from mvcap.world import get_scene, resolve_rig

    rig_spec, sep, camera = rest.rpartition("/")
    if not sep or not rig_spec or not camera:
        raise ConfigError(
            f"camera URL {url!r}: expected replay://mock/<paper|ring>/<camera> or replay://mock//path/rig.json/<camera>"
        )
    fps = config.fps or DEFAULT_FPS
    seed = config.seed or 0
    try:
        scene = get_scene(config.scene or DEFAULT_SCENE, seed, fps)
        rig = resolve_rig(rig_spec, scene)
    except MvcapError as err:
        raise ConfigError(f"camera URL {url!r}: {err}") from err
    index = _camera_index(url, rig, camera)
    d = MockCameraConfig.model_validate({})
    renderer = MockRenderer(rig, scene, seed=seed, noise_sigma=d.noise_sigma, exposure_us=d.exposure_us,
                            background=d.background, marker_peak=d.marker_peak, gain_db=d.gain_db)  # fmt: skip
    frames = []
    for k in range(config.frames):
        scene_frame = (config.start_frame + round(k * scene.rate_hz / fps)) % scene.n_frames
        frames.append(renderer.render(index, scene_frame))
    cam = rig.cameras[index]
    return ReplayCamera(url, tuple(frames), cam.id, config, f"replay-{rig.name}-{cam.name}", d.exposure_us)


def _from_folder(url: str, folder: str, config: ReplayCameraConfig, context: CaptureContext) -> ReplayCamera:
    """The first `config.frames` images of `folder` (name order), each read as 8-bit grey."""
    import cv2

    root = Path(folder).expanduser()
    if not root.is_dir():
        raise DeviceNotFoundError(
            url, f"{root} is not a folder; give a folder of images (mvcap render --out)"
        )
    files = sorted(p for p in root.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)[: config.frames]
    if not files:
        raise DeviceNotFoundError(url, f"{root} holds no images ({', '.join(IMAGE_SUFFIXES)})")
    frames: list[ImageU8] = []
    for p in files:
        img = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise DeviceNotFoundError(url, f"{p} could not be read as an image")
        if frames and img.shape != frames[0].shape:
            raise DeviceNotFoundError(url, f"{p} is {img.shape[1]}×{img.shape[0]}, the first image "
                                      f"{frames[0].shape[1]}×{frames[0].shape[0]}; one camera's frames share a size")  # fmt: skip
        frames.append(np.ascontiguousarray(img, dtype=np.uint8))
    camera_id = config.camera_id if config.camera_id is not None else context.camera_index
    return ReplayCamera(url, tuple(frames), camera_id, config, f"replay-{root.name}")


def open_camera(url: str, options: ReplayCameraConfig, context: CaptureContext) -> ReplayCamera:
    """Opener of `drivers.registry` for `replay://mock/<preset>/<camera>` and `replay:///path/folder`.

    All frames are loaded here, before the first grab; from the `CaptureContext` it takes the frame rate, the
    scene, the seed and the trigger epoch, unless the options set them.
    """
    config = with_capture_context(options, url, context)
    config = with_context(config, url, {"fps": DEFAULT_FPS})
    kind, where = _source(url)
    if kind == MOCK_SOURCE:
        return _from_mock(url, where, config)
    return _from_folder(url, where, config, context)
