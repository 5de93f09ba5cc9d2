"""The scheme table: cameras and the trigger box opened by URL, the capture context each backend takes from,
how each backend is synchronised, and a drivers package without import circles."""

from __future__ import annotations

import ast
import importlib
import typing
from pathlib import Path

import pytest

from drivers.base import CaptureContext, unsynchronised_reason
from drivers.config import CAMERA_OPTIONS, CameraConfigModel, MockCameraConfig, OpenCVCameraConfig
from drivers.registry import (
    BACKENDS,
    camera_schemes,
    camera_sync_source,
    open_camera,
    open_trigger_box,
    trigger_backend,
)
from drivers.trigger import FreeRunTrigger
from mvcap.errors import ConfigError
from tests.test_drivers_v4l2 import write_video

DRIVERS = Path(__file__).resolve().parents[1] / "drivers"


def _imports_of_drivers() -> dict[str, set[str]]:
    """Every module of `drivers` → the modules of `drivers` it imports (lazy imports inside functions too)."""
    modules = {f"drivers.{p.stem}": p for p in DRIVERS.glob("*.py") if p.stem != "__init__"}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        deps: set[str] = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module:
                targets = [node.module, *(f"{node.module}.{a.name}" for a in node.names)]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            deps |= {t for t in targets if t in modules and t != name}
        graph[name] = deps
    return graph


def test_drivers_have_no_import_circle_and_the_contracts_import_no_backend() -> None:
    graph = _imports_of_drivers()

    def reaches(start: str, goal: str, seen: set[str]) -> bool:
        return any(d == goal or (d not in seen and reaches(d, goal, seen | {d})) for d in graph[start])

    circles = sorted(m for m in graph if reaches(m, m, {m}))
    assert circles == []
    assert graph["drivers.base"] == set()
    assert graph["drivers.config"] <= {"drivers.base"}  # options may use the contracts' types, no backend
    assert graph["drivers.registry"] == {"drivers.base", "drivers.config"}  # backends only lazily, by name


def test_every_camera_scheme_has_its_options_class_in_the_union() -> None:
    union_members = set(typing.get_args(CameraConfigModel))
    for scheme in camera_schemes():
        backend = BACKENDS[scheme]
        assert CAMERA_OPTIONS[scheme] is backend.options and backend.options in union_members
        assert scheme in typing.get_args(backend.options.model_fields["kind"].annotation)
        module, func = backend.target.split(":")
        assert callable(getattr(importlib.import_module(module), func)), backend.target
    assert set(CAMERA_OPTIONS) == set(camera_schemes())


def test_sync_source_comes_from_the_backend_not_the_url() -> None:
    assert camera_sync_source("mock://paper/0") == "software-schedule"
    assert camera_sync_source("aravis://Fake_1") == "trigger-input"
    assert camera_sync_source("v4l2:///dev/video0") == "trigger-input"
    assert camera_sync_source("file:///x.avi") == "none"
    assert "shared software schedule" in unsynchronised_reason(["software-schedule"] * 3)
    assert "free-run" in unsynchronised_reason(["software-schedule", "trigger-input"])
    assert "free-run" in unsynchronised_reason([])


def test_file_camera_takes_index_and_rate_from_the_context_unless_its_options_set_them(
    tmp_path: Path,
) -> None:
    url = f"file://{write_video(tmp_path / 'v.avi')}"
    cam = open_camera(url, {"realtime": False}, CaptureContext(camera_index=5, fps_hz=90.0, scene="paper"))
    assert cam.grab().camera_id == 5 and cam.info.settings["fps"] == pytest.approx(90.0)
    cam.close()
    cam = open_camera(url, {"realtime": False, "camera_id": 2, "fps": 30.0}, CaptureContext(5, 90.0))
    assert cam.grab().camera_id == 2 and cam.info.settings["fps"] == pytest.approx(30.0)
    cam.close()
    validated = OpenCVCameraConfig(kind="file", realtime=False)  # an already validated model is accepted
    cam = open_camera(url, validated, CaptureContext(camera_index=1))
    assert cam.grab().camera_id == 1
    cam.close()
    with pytest.raises(ConfigError, match="MockCameraConfig, not OpenCVCameraConfig"):
        open_camera(url, MockCameraConfig())


def test_mock_camera_takes_scene_rate_seed_and_epoch_from_the_context() -> None:
    epoch_ns = 1_000_000_000
    context = CaptureContext(camera_index=0, fps_hz=50.0, scene="paper", seed=3, trigger_epoch_ns=epoch_ns)
    cam = open_camera("mock://paper/1", {"realtime": False}, context)
    settings = cam.info.settings
    assert (settings["fps"], settings["scene"]) == (50.0, "paper")
    frame = cam.grab()
    assert frame.camera_id == 1  # the URL's camera, not the context's index
    assert frame.t_sensor_ns == epoch_ns  # trigger 0 at the shared epoch
    cam.close()
    cam = open_camera("mock://paper/1", {"realtime": False, "scene": "walk", "fps": 25.0}, context)
    assert (cam.info.settings["fps"], cam.info.settings["scene"]) == (25.0, "walk")
    cam.close()


@pytest.mark.parametrize(
    ("url", "scheme"),
    [
        (None, "free-run"),
        ("", "free-run"),
        ("free-run", "free-run"),
        ("/dev/mvcap/trigger", "serial"),
        ("COM3", "serial"),
        ("loop://", "loop"),
        ("rfc2217://box:7000", "rfc2217"),
        ("socket://box:7000", "socket"),
    ],
)
def test_trigger_urls_share_the_scheme_table(url: str | None, scheme: str) -> None:
    backend = trigger_backend(url)
    assert backend.scheme == scheme and backend.kind == "trigger"


def test_unknown_schemes_are_config_errors_listing_the_known_ones() -> None:
    with pytest.raises(ConfigError, match=r"unknown scheme 'mock'.*loop://"):
        open_trigger_box("mock://paper/0")
    with pytest.raises(ConfigError, match=r"unknown scheme 'loop'.*mock://"):
        open_camera("loop://", {})
    box = open_trigger_box(None, {"rate_hz": 100.0})
    assert isinstance(box, FreeRunTrigger) and box.status()["synchronised"] is False
    box.close()
