"""GenICam cameras (GigE Vision, USB3 Vision) through Aravis: the `aravis://<device-id>` backend.

Responsible for: finding the camera by its Aravis device id (`Fake_1` enables Aravis's in-process fake camera;
`mvcap list-devices` prints real ids), setting region, pixel format, frame rate, exposure, gain, trigger mode
and source, and the stream buffers; grabbing with `timeout_pop_buffer` and giving every buffer back to the stream
(explicit ownership: a frame's pixels are copied out before the buffer is pushed back); frame id (16-bit GigE
ids unwrapped) and the camera's own timestamp from the buffer; counts of bad buffers, missing frame ids and
timeouts (`stats()`). GLib errors are turned into `DriverError`s at this boundary.
Binding: OpenCV's `CAP_ARAVIS` when this OpenCV build has it (the camera is then a `drivers.opencv.OpenCVCamera`;
PyPI wheels lack it), else the GObject bindings
(`gi.repository.Aravis` from apt `gir1.2-aravis-0.8` with PyGObject, or the `aravis-python` wheel).
NOT responsible for: threads, reconnection with backoff (`appliance.capture` re-opens after a `DriverError`),
frame-set assembly, colour (8-bit single-channel only), or GenTL producers (harvesters) — not supported.

`t_sensor_ns` is the camera clock (`ArvBuffer.get_timestamp()`, or the system timestamp if the camera gives 0);
it is not in the `time.monotonic_ns()` domain. `t_host_ns` is `time.monotonic_ns()` right after the pop.
"""

from __future__ import annotations

import contextlib
import logging
import time
from typing import Any
from urllib.parse import unquote

import numpy as np

from drivers.base import CameraDevice, CameraInfo, CaptureContext, SettingRange, trigger_set_rate
from drivers.config import AravisCameraConfig, camera_setting_ranges, validate_options, with_context
from mvcap.errors import ConfigError, DeviceNotFoundError, DeviceTimeoutError, DriverError
from mvcap.messages import Frame

log = logging.getLogger(__name__)

_INSTALL_HINT = (
    "install apt packages gir1.2-aravis-0.8 libgirepository1.0-dev libcairo2-dev pkg-config, then "
    "`pip install 'mvcap[aravis]'` (PyGObject<3.51)"
)
_GEV_ID_MAX = 0xFFFF  # GigE Vision 1.x block ids: 16 bit, 0 reserved, so they wrap 65535 -> 1


def load_aravis() -> Any:
    """Import Aravis 0.8's GObject bindings, or raise `DeviceNotFoundError` saying what to install."""
    try:
        import gi

        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis
    except (ImportError, ValueError) as err:
        try:  # the `aravis-python` wheel bundles libaravis + typelib and sets GI_TYPELIB_PATH
            from aravis import Aravis
        except ImportError:
            raise DeviceNotFoundError("aravis", f"Aravis is not available ({err}); {_INSTALL_HINT}") from err
    return Aravis


def device_id_from_url(url: str) -> str:
    """`aravis://Fake_1` → "Fake_1"; percent-escapes decoded (device ids may contain spaces)."""
    if not url.startswith("aravis://"):
        raise ConfigError(f"camera URL {url!r} is not an aravis:// URL")
    device_id = unquote(url.removeprefix("aravis://")).strip("/")
    if not device_id:
        raise ConfigError(
            f"camera URL {url!r} names no device; use aravis://<device-id> as `mvcap list-devices` prints it, "
            "e.g. aravis://Fake_1"
        )
    return device_id


def list_aravis_devices(enable_fake: bool = False) -> list[dict[str, str]]:
    """Every camera Aravis sees: id, url, vendor, model, serial, protocol, address."""
    arv = load_aravis()
    if enable_fake:
        arv.enable_interface("Fake")
    arv.update_device_list()
    out = []
    for i in range(arv.get_n_devices()):
        dev_id = arv.get_device_id(i)
        out.append(
            {
                "id": dev_id,
                "url": f"aravis://{dev_id.replace(' ', '%20')}",
                "vendor": arv.get_device_vendor(i) or "",
                "model": arv.get_device_model(i) or "",
                "serial": arv.get_device_serial_nbr(i) or "",
                "protocol": arv.get_device_protocol(i) or "",
                "address": arv.get_device_address(i) or "",
            }
        )
    return out


def open_camera(url: str, options: AravisCameraConfig, context: CaptureContext) -> CameraDevice:
    """Opener of `drivers.registry` for `aravis://`: pick the binding, open.

    From the `CaptureContext` it takes the frame rate and the camera index (`Frame.camera_id`) unless set.
    """
    device_id = device_id_from_url(url)
    config = with_context(options, url, {"camera_id": context.camera_index, "fps": context.fps_hz})
    if config.backend == "gi":
        return AravisCamera.create(url, config)
    import cv2

    has_cv_aravis = bool(cv2.videoio_registry.hasBackend(cv2.CAP_ARAVIS))
    if config.backend == "opencv" and not has_cv_aravis:
        raise DriverError(
            url,
            'this OpenCV build has no Aravis backend (PyPI wheels never do); set backend = "gi" or "auto"',
        )
    if not has_cv_aravis:
        return AravisCamera.create(url, config)
    from drivers.opencv import open_opencv_aravis

    return open_opencv_aravis(url, config, _device_index(url, device_id))


def _device_index(url: str, device_id: str) -> int:
    """Aravis's index of a device (OpenCV's CAP_ARAVIS opens by index): a number as is, an id looked up."""
    if device_id.isdigit():
        return int(device_id)
    ids = [d["id"] for d in list_aravis_devices(enable_fake=device_id.startswith("Fake_"))]
    if device_id not in ids:
        raise DeviceNotFoundError(url, f"Aravis sees no {device_id!r} (it sees {ids}); check the cable")
    return ids.index(device_id)


class AravisCamera:
    """One open Aravis camera with a running stream. `create()` opens it; `__init__` takes open objects."""

    def __init__(self, camera: Any, stream: Any, url: str, config: AravisCameraConfig, aravis: Any) -> None:
        self._cam = camera
        self._stream = stream
        self._arv = aravis
        self.config = config
        self.url = url
        self._log = log.getChild(device_id_from_url(url))
        self._closed = False
        self._final_stream_stats: dict[str, int] = {}
        self._lost = False
        self._last_id = -1
        self._seq = -1
        self._last_ts = -1
        self._exposure_us = float(
            _safe(camera.get_exposure_time) or np.nan
        )  # cached: no register read per frame
        self._stats = {"frames": 0, "bad_buffers": 0, "missing_frames": 0, "timeouts": 0, "time_backwards": 0}
        self._ranges = _device_ranges(camera)  # feature limits do not change while the camera is open
        with contextlib.suppress(Exception):  # not every device type has the signal
            camera.get_device().connect("control-lost", self._on_control_lost)
        self._info = CameraInfo(
            url=url,
            model=f"{_safe(camera.get_vendor_name)} {_safe(camera.get_model_name)}".strip(),
            serial=_safe(camera.get_device_serial_number) or _safe(camera.get_device_id),
            image_size=(int(camera.get_region()[2]), int(camera.get_region()[3])),
            pixel_format=_safe(camera.get_pixel_format_as_string) or config.pixel_format,
            hardware_trigger=bool(_safe(camera.dup_available_trigger_sources)),
            hardware_timestamps=True,
            settings=self._report(),
        )

    @classmethod
    def create(cls, url: str, config: AravisCameraConfig) -> AravisCamera:
        """Open, configure and start the camera; on any failure stop it again and raise `DriverError`."""
        arv = load_aravis()
        device_id = device_id_from_url(url)
        if device_id.startswith("Fake_"):
            arv.enable_interface("Fake")
        try:
            cam = arv.Camera.new(device_id)
        except Exception as err:  # GLib.Error
            raise DeviceNotFoundError(
                url,
                f"no Aravis camera {device_id!r} ({err}); check power and network/USB, then run "
                "`mvcap list-devices` for the ids Aravis sees",
            ) from err
        stream = None
        try:
            _configure(cam, url, config)
            stream = cam.create_stream(None, None)
            payload = cam.get_payload()
            for _ in range(config.buffer_count):
                stream.push_buffer(arv.Buffer.new_allocate(payload))
            cam.start_acquisition()
            return cls(cam, stream, url, config, arv)
        except Exception as err:  # GLib.Error, TypeError from bad values
            with contextlib.suppress(Exception):
                cam.stop_acquisition()
            raise DriverError(
                url,
                f"cannot configure and start the camera ({err}); check the settings against its limits",
            ) from err

    @property
    def info(self) -> CameraInfo:
        return self._info

    @property
    def setting_ranges(self) -> dict[str, SettingRange]:
        """ExposureTime, Gain and (free-running) AcquisitionFrameRate limits as the camera reports them (read once
        at open); with TriggerMode on the frame rate is the trigger's, read-only."""
        ranges = dict(self._ranges)
        if self.config.trigger_mode == "on":
            fps = float(_safe(self._cam.get_frame_rate) or self.config.fps or 0.0) if self._cam else 0.0
            why = f"TriggerMode on ({self.config.trigger_source}): the trigger box's rate, [capture] fps_hz"
            ranges["fps_hz"] = trigger_set_rate(fps, why)
        return ranges

    def stats(self) -> dict[str, int]:
        """frames, bad_buffers, missing_frames (frame-id gaps), timeouts, time_backwards, and stream counters."""
        out: dict[str, int] = dict(self._stats)
        if self._stream is None:
            return out | self._final_stream_stats
        with contextlib.suppress(Exception):
            for i in range(self._stream.get_n_infos()):
                out[f"stream_{self._stream.get_info_name(i)}"] = int(self._stream.get_info_uint64(i))
        return out

    def grab(self, timeout_s: float = 1.0) -> Frame:
        """The next good frame; bad buffers are counted and skipped until `timeout_s` runs out."""
        if self._closed:
            raise DriverError(self.url, "camera is closed; open it again")
        deadline_ns = time.monotonic_ns() + int(timeout_s * 1e9)
        while True:
            if self._lost:
                raise DriverError(self.url, "lost control of the camera (unplugged?); it must be re-opened")
            remaining_us = (deadline_ns - time.monotonic_ns()) // 1000
            if remaining_us <= 0:
                self._stats["timeouts"] += 1
                raise DeviceTimeoutError(
                    self.url,
                    f"no frame within {timeout_s:g} s; check the cable, the trigger box (trigger_mode="
                    f"{self.config.trigger_mode}) and the frame rate",
                )
            buf = self._stream.timeout_pop_buffer(remaining_us)
            t_host_ns = time.monotonic_ns()
            if buf is None:
                continue
            try:
                frame = self._to_frame(buf, t_host_ns)
            finally:
                self._stream.push_buffer(buf)  # the stream owns the buffer again
            if frame is not None:
                return frame

    def _to_frame(self, buf: Any, t_host_ns: int) -> Frame | None:
        if buf.get_status() != self._arv.BufferStatus.SUCCESS:
            self._stats["bad_buffers"] += 1
            return None
        w, h = int(buf.get_image_width()), int(buf.get_image_height())
        data = buf.get_data()  # a copy: safe after the buffer goes back to the stream
        if len(data) < w * h:
            self._stats["bad_buffers"] += 1
            return None
        image = np.frombuffer(data, dtype=np.uint8, count=w * h).reshape(h, w)  # read-only
        t_sensor_ns = int(buf.get_timestamp()) or int(buf.get_system_timestamp())
        if t_sensor_ns <= self._last_ts:
            self._stats["time_backwards"] += 1
        self._last_ts = t_sensor_ns
        self._stats["frames"] += 1
        return Frame(
            camera_id=self.config.camera_id or 0,
            driver_seq=self._next_seq(int(buf.get_frame_id())),
            trigger_seq=-1,
            t_sensor_ns=t_sensor_ns,
            t_host_ns=t_host_ns,
            image=image,
            exposure_us=self._exposure_us,
        )

    def _next_seq(self, frame_id: int) -> int:
        """Unwrap the buffer's frame id into a sequence that only grows; count the ids that never came."""
        if self._last_id < 0:
            step = 1
        elif frame_id > self._last_id:
            step = frame_id - self._last_id
        elif self._last_id > _GEV_ID_MAX - 256 and frame_id < 256:
            step = frame_id + _GEV_ID_MAX - self._last_id  # 16-bit wrap, id 0 skipped
        else:
            step = 1  # camera restarted its counter: keep our sequence going
        self._stats["missing_frames"] += step - 1
        self._last_id = frame_id
        self._seq += step
        return self._seq

    def apply_settings(self, settings: dict[str, Any]) -> dict[str, Any]:
        """Change exposure_us, gain_db, fps, trigger_mode ("on"/"off"), trigger_source while streaming."""
        if "fps_hz" in settings:  # the API's name (`drivers.base.CAMERA_SETTINGS`) for the option `fps`
            settings = {k: v for k, v in settings.items() if k != "fps_hz"} | {"fps": settings["fps_hz"]}
        merged = self.config.model_dump() | settings
        new = validate_options(AravisCameraConfig, self.url, merged)
        unknown = set(settings) - {"exposure_us", "gain_db", "fps", "trigger_mode", "trigger_source"}
        if unknown:
            raise ConfigError(
                f"{self.url}: cannot change {sorted(unknown)} while streaming; re-open the camera"
            )
        try:
            _configure_live(self._cam, new)
        except Exception as err:  # GLib.Error
            raise DriverError(self.url, f"camera refused settings {settings} ({err})") from err
        self.config = new
        self._exposure_us = float(_safe(self._cam.get_exposure_time) or np.nan)
        return self._report()

    def _report(self) -> dict[str, Any]:
        cam = self._cam
        return {
            "exposure_us": _safe(cam.get_exposure_time),
            "gain_db": _safe(cam.get_gain),
            "fps": _safe(cam.get_frame_rate),
            "fps_hz": _safe(cam.get_frame_rate),
            "trigger_mode": (_safe(lambda: cam.get_string("TriggerMode")) or "off").lower(),
            "trigger_source": _safe(cam.get_trigger_source),
            "pixel_format": _safe(cam.get_pixel_format_as_string),
            "buffer_count": self.config.buffer_count,
        }

    def _on_control_lost(self, *_: Any) -> None:
        self._lost = True
        self._log.warning("lost control of %s", self.url)

    def close(self) -> None:
        """Stop acquisition and drop the camera and stream. Idempotent; never raises."""
        if self._closed:
            return
        self._closed = True
        with contextlib.suppress(Exception):
            self._cam.stop_acquisition()
        self._final_stream_stats = {k: v for k, v in self.stats().items() if k.startswith("stream_")}
        self._stream = None
        self._cam = None

    def __enter__(self) -> AravisCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _safe(getter: Any) -> Any:
    """A feature the camera may not have: its value, or None."""
    try:
        return getter()
    except Exception:  # GLib.Error for a missing GenICam node
        return None


def _device_ranges(cam: Any) -> dict[str, SettingRange]:
    """The camera's own ExposureTime / Gain bounds; a feature it lacks is left out, one whose bounds cannot be
    read falls back to `AravisCameraConfig`'s."""
    static = camera_setting_ranges("aravis")
    features = {
        "exposure_us": (cam.is_exposure_time_available, cam.get_exposure_time_bounds),
        "gain_db": (cam.is_gain_available, cam.get_gain_bounds),
        "fps_hz": (cam.is_frame_rate_available, cam.get_frame_rate_bounds),
    }
    out: dict[str, SettingRange] = {}
    for name, (available, bounds) in features.items():
        if _safe(available) is False:
            continue
        try:
            low, high = bounds()
        except Exception:  # GLib.Error: the device has no readable limits
            out[name] = static[name]
            continue
        out[name] = SettingRange(float(low), float(high), static[name].unit)
    return out


def _configure(cam: Any, url: str, config: AravisCameraConfig) -> None:
    """Region and pixel format (only while stopped), then the live settings."""
    if config.width is not None or config.height is not None or config.offset_x or config.offset_y:
        sensor_w, sensor_h = cam.get_sensor_size()
        w = config.width or sensor_w - config.offset_x
        h = config.height or sensor_h - config.offset_y
        cam.set_region(config.offset_x, config.offset_y, w, h)
        region = cam.get_region()
        if (int(region[2]), int(region[3])) != (w, h):
            raise ConfigError(f"{url}: camera set region {tuple(region)} instead of {w}x{h}")
    cam.set_pixel_format_from_string(config.pixel_format)
    _configure_live(cam, config)


def _configure_live(cam: Any, config: AravisCameraConfig) -> None:
    # Aravis' set_frame_rate switches FrameStart triggering off, so the rate goes first and the trigger last.
    if config.fps is not None:
        cam.set_frame_rate(config.fps)
    if config.exposure_us is not None:
        with contextlib.suppress(Exception):
            cam.set_exposure_time_auto(0)  # ARV_AUTO_OFF; absent on cameras without auto exposure
        cam.set_exposure_time(config.exposure_us)
    if config.gain_db is not None:
        with contextlib.suppress(Exception):
            cam.set_gain_auto(0)
        cam.set_gain(config.gain_db)
    if config.trigger_mode == "on":
        cam.set_trigger(config.trigger_source)
    else:
        with contextlib.suppress(Exception):
            cam.clear_triggers()
