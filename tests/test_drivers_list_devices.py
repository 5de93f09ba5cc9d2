"""`mvcap list-devices` through the real CLI entry point."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

import drivers.aravis
from cli.main import main
from drivers.v4l2 import list_v4l2_devices
from mvcap.errors import DeviceNotFoundError


def test_lists_every_backend_with_urls(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["list-devices", "--json", "--fake"]) == 0
    sections = json.loads(capsys.readouterr().out)
    assert set(sections) == {"v4l2", "aravis", "serial", "mock"}
    assert "mock://paper/0" in {d["url"] for d in sections["mock"]["devices"]}
    if sections["aravis"]["available"]:
        assert "aravis://Fake_1" in {d["url"] for d in sections["aravis"]["devices"]}
    else:
        assert "install" in sections["aravis"]["reason"]
    assert sections["serial"]["available"] is True


def test_unavailable_backend_is_explained(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    def missing() -> None:
        raise DeviceNotFoundError("aravis", "Aravis is not available (No module named 'gi'); install ...")

    monkeypatch.setattr(drivers.aravis, "load_aravis", missing)
    assert main(["list-devices"]) == 0
    out = capsys.readouterr().out
    assert "Aravis (GenICam) cameras:\n  unavailable: aravis: Aravis is not available" in out
    assert "Mock cameras:" in out


def test_v4l2_stable_names_come_first(tmp_path: Path) -> None:
    dev = tmp_path  # a fake /dev tree: real files and symlinks, as udev makes them
    (dev / "video0").touch()
    (dev / "video1").touch()
    (dev / "v4l" / "by-id").mkdir(parents=True)
    (dev / "v4l" / "by-id" / "usb-Cam_123-video-index0").symlink_to(dev / "video0")
    found = list_v4l2_devices(dev)
    assert [d["kind"] for d in found] == ["link", "node"]
    assert found[0]["url"].startswith("v4l2://") and found[0]["target"].endswith("video0")
    assert found[1]["path"].endswith("video1")


def test_registry_lists_every_backend_and_explains_a_missing_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from drivers.registry import list_devices

    found = list_devices(enable_fake=True)
    assert set(found) == {"v4l2", "aravis", "serial", "mock"}
    assert "mock://ring/7" in {d["url"] for d in found["mock"].devices}
    assert found["serial"].available and found["mock"].title == "Mock cameras"

    def missing() -> None:
        raise DeviceNotFoundError("aravis", "Aravis is not available (No module named 'gi'); install ...")

    monkeypatch.setattr(drivers.aravis, "load_aravis", missing)
    aravis = list_devices()["aravis"]
    assert not aravis.available and "install" in aravis.reason and aravis.devices == []
