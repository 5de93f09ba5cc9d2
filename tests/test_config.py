"""The TOML config: the embedded default runs the mock studio; bad files are refused with the file, the field
and the problem; `mvcap check-config` says what a file would run."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from appliance.config import AppConfig, default_config, load_config
from mvcap.errors import ConfigError

MVCAP = [sys.executable, "-m", "cli"]
GOOD = """
schema_version = 1
rig = "paper"
scene = "walk"
[capture]
fps_hz = 100
[server]
port = 9000
token = "abcdefgh12"
[trigger]
url = "loop://"
[[cameras]]
url = "mock://paper/0"
settings = { exposure_us = 800.0 }
[[cameras]]
url = "mock://paper/1"
"""


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "mvcap.toml"
    p.write_text(text)
    return p


def test_embedded_default_is_eight_mock_cameras_on_localhost() -> None:
    c = default_config()
    assert [cam.url for cam in c.cameras] == [f"mock://paper/{i}" for i in range(8)]
    assert (c.rig, c.scene, c.trigger) == ("paper", "walk", None)
    assert c.server.host == "127.0.0.1" and c.server.token is None
    assert c.capture.fps_hz > 0


def test_good_file_loads_and_redacts_the_token(tmp_path: Path) -> None:
    c = load_config(write(tmp_path, GOOD))
    assert c.cameras[0].settings.exposure_us == 800.0
    assert c.trigger is not None and c.trigger.url == "loop://"
    red = c.redacted()
    assert red["server"]["token"] == "***" and "abcdefgh12" not in str(red)
    assert c.with_server(port=9100).server.port == 9100


@pytest.mark.parametrize(
    ("change", "field", "problem"),
    [
        (("fps_hz = 100", "fps_hz = -5"), "capture.fps_hz", "greater than 0"),
        (("port = 9000", "port = 70000"), "server.port", "less than or equal to 65535"),
        (("[capture]", "[capture]\nfsp_hz = 3"), "capture.fsp_hz", "Extra inputs are not permitted"),
        (('url = "mock://paper/1"', 'url = "paper/1"'), "cameras.1.url", "should match pattern"),
        (
            ("exposure_us = 800.0", "exposure_us = 0.0"),
            "cameras.0.settings.exposure_us",
            "greater than or equal",
        ),
        (('token = "abcdefgh12"', 'token = "short"'), "server.token", "at least 8"),
    ],
)
def test_bad_values_name_the_file_the_field_and_the_problem(
    tmp_path: Path, change: tuple[str, str], field: str, problem: str
) -> None:
    path = write(tmp_path, GOOD.replace(*change))
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and problem in msg


def test_wrong_schema_version_and_broken_toml_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="schema_version: 2 is not supported"):
        load_config(write(tmp_path, GOOD.replace("schema_version = 1", "schema_version = 2")))
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_config(write(tmp_path, "cameras = [\n"))
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.toml")


def test_every_field_has_a_title_and_description() -> None:
    schema = AppConfig.model_json_schema()
    missing = []
    for name, model in {"AppConfig": schema, **schema.get("$defs", {})}.items():
        for field, prop in model.get("properties", {}).items():
            if not prop.get("description") or not prop.get("title"):
                missing.append(f"{name}.{field}")
    assert missing == []


def test_recordings_folder_follows_state_directory(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", "/var/lib/mvcap")
    assert str(default_config().recording.resolved_folder()) == "/var/lib/mvcap/recordings"
    monkeypatch.delenv("STATE_DIRECTORY")
    assert str(default_config().recording.resolved_folder()) == "recordings"


def test_check_config_command(tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONWARNINGS": "ignore"}
    ok = subprocess.run(
        [*MVCAP, "check-config", str(write(tmp_path, GOOD))],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        check=False,
    )
    assert ok.returncode == 0, ok.stderr
    assert "OK" in ok.stdout and "2 cameras at 100 Hz" in ok.stdout and "with a token" in ok.stdout
    bad = subprocess.run(
        [*MVCAP, "check-config", str(write(tmp_path, GOOD.replace("fps_hz = 100", "fps_hz = 0")))],
        capture_output=True, text=True, timeout=60, env=env, check=False,
    )  # fmt: skip
    assert bad.returncode == 2
    assert "capture.fps_hz" in bad.stderr and "Traceback" not in bad.stderr


def test_calibration_threshold_defaults_match_the_reports_own() -> None:
    """The config repeats the report's limits (so reading a config never imports scipy); they must agree."""
    import dataclasses

    from appliance.config import CalibrationThresholds
    from calibration.report import QualityThresholds

    report = dataclasses.asdict(QualityThresholds())
    assert {k: report[k] for k in CalibrationThresholds.model_fields} == CalibrationThresholds().model_dump()


def test_camera_options_are_the_backends_typed_options(tmp_path: Path) -> None:
    """Each camera's options are checked by its URL scheme's class at load; unset ones stay unset."""
    text = GOOD.replace(
        'url = "mock://paper/1"',
        'url = "mock://paper/1"\noptions = { noise_sigma = 3.5, ghosts_per_frame = 1.0 }',
    )
    c = load_config(write(tmp_path, text))
    assert c.cameras[0].backend_options() == {}
    assert c.cameras[1].backend_options() == {"noise_sigma": 3.5, "ghosts_per_frame": 1.0}
    assert c.redacted()["cameras"][1]["options"] == {"noise_sigma": 3.5, "ghosts_per_frame": 1.0}
    # --host/--port re-validate the file: the options the file leaves unset must stay unset
    assert c.with_server(port=9100).cameras[1].backend_options() == c.cameras[1].backend_options()


@pytest.mark.parametrize(
    ("url", "options", "field", "problem"),
    [
        ("aravis://Fake_1", 'pixel_fromat = "GREY"', "cameras.1.options.pixel_fromat", "Extra inputs"),
        ("file:///tmp/take.avi", "realtime = 3", "cameras.1.options.realtime", "valid boolean"),
        ("mock://paper/1", "fps = 0", "cameras.1.options.fps", "greater than 0"),
        ("rtsp://cam/1", "", "cameras.1", "unknown camera scheme 'rtsp'"),
    ],
)
def test_bad_camera_options_name_the_file_the_camera_and_the_field(
    tmp_path: Path, url: str, options: str, field: str, problem: str
) -> None:
    text = GOOD.replace('url = "mock://paper/1"', f'url = "{url}"\noptions = {{ {options} }}')
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert str(path) in msg and field in msg and problem in msg
    assert url in msg


@pytest.mark.parametrize("command", ["check-config", "run"])
def test_misspelt_camera_option_is_refused_at_load(tmp_path: Path, command: str) -> None:
    """`mvcap check-config` and `mvcap run` refuse a typo in a camera's options before opening anything."""
    text = GOOD.replace(
        'url = "mock://paper/1"', 'url = "aravis://Fake_1"\noptions = {pixel_fromat = "GREY"}'
    )
    path = write(tmp_path, text)
    args = [str(path)] if command == "check-config" else ["--config", str(path), "--port", "0"]
    bad = subprocess.run(
        [*MVCAP, command, *args],
        capture_output=True, text=True, timeout=60, env={**os.environ, "PYTHONWARNINGS": "ignore"}, check=False,
    )  # fmt: skip
    assert bad.returncode == 2, bad.stdout + bad.stderr
    lines = bad.stderr.strip().splitlines()
    assert len(lines) == 1, bad.stderr
    assert str(path) in lines[0] and "aravis://Fake_1" in lines[0] and "options.pixel_fromat" in lines[0]
    assert "pixel_format" in lines[0]  # the options it could have meant
