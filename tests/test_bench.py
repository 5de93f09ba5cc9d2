"""`mvcap bench --smoke` through the real console script: it runs, starts `mvcap run`, and writes the report.

Speed is never asserted here (a shared CI machine says nothing about the appliance); only that every part ran
and the files a user reads are there with their keys.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

import cli.commands.bench
from cli.main import main
from tests.cli import run_mvcap


@pytest.mark.slow
def test_bench_smoke_writes_json_and_markdown(tmp_path: Path) -> None:
    out = tmp_path / "bench"
    proc = run_mvcap("bench", "--smoke", "--out", str(out), timeout_s=300)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    result = json.loads((out / "bench.json").read_text())
    for key in (
        "offline_framesets_per_s",
        "fusion_only_framesets_per_s",
        "live",
        "scaling",
        "peers",
        "machine",
        "memory",
        "targets",
    ):
        assert key in result, key
    assert "paper" in result["offline_framesets_per_s"]
    assert result["offline_framesets_per_s"]["paper"]["median"] > 0
    for run in ("120", "240", "replay_240_8cam", "replay_240_16cam", "replay_240_8cam_qtm"):
        live = result["live"][run]
        assert "error" not in live, live
        assert {"p50_ms", "p99_ms", "dropped"} <= set(live)
        assert live["messages"] > 0
    assert result["live"]["replay_240_16cam"]["cameras"] == 16
    assert result["live"]["replay_240_8cam"]["source"] == "replay"
    assert not result["live"]["replay_240_8cam"]["qtm_rt"]  # the QTM clients have a run of their own
    qtm = result["live"]["replay_240_8cam_qtm"]["qtm_rt"]  # a qtm-rt client beside the WebSocket ones
    assert qtm["frames_compared"] > 0 and qtm["missing_vs_ws"] == 0
    assert qtm["added_frames_compared"] > 0 and "same event loop" in qtm["added_definition"]
    assert {"p50", "p99"} <= set(qtm["set_complete_to_qtm_received"]) and "p99" in qtm["added_over_ws_ms"]
    overload = result["overload"]
    assert "error" not in overload, overload
    assert {"p99_ms", "frame_period_ms"} <= set(overload) and overload["hogs"] == 2
    assert overload["frame_period_ms"] == pytest.approx(1000 / 240, abs=1e-3)
    unit = overload["as_unit"]  # the same run with the appliance at its systemd unit's Nice= (-5)
    assert unit["nice"] == -5 and unit["hogs"] == 2
    assert "p99_ms" in unit if os.geteuid() == 0 else "CAP_SYS_NICE" in unit["error"]
    assert "the systemd unit's Nice=-5" in (out / "bench.md").read_text()
    assert result["startup_s"] > 0
    cpu = result["default_run_cpu_percent"]  # the default run's share of all the cores, beside its status's
    assert 0 < cpu["machine_percent"] <= 100 and cpu["cores"] == result["machine"]["cores"]
    assert "CPU of the default `mvcap run`" in (out / "bench.md").read_text()
    assert {"median", "min", "max"} <= set(result["detection_ms_per_frame"])
    assert result["detection_ms_per_frame"]["median"] > 0
    assert result["offline"]["kernels"] in ("numba", "numpy")  # and the NumPy reference measured beside it
    assert result["offline"]["numpy_reference"]["detection_ms_per_frame"]["median"] > 0
    assert result["offline"]["modes"]["nview"]["whole_2_workers"]["median"] > 0  # detection in 2 processes
    scaling = result["scaling"]["modes"]
    assert set(scaling) == {"nview", "paper"}  # the default mode and the paper's
    for mode in scaling.values():
        assert set(mode["markers_8_cameras"]) == {"25", "100", "200"}
        assert set(mode["cameras_25_markers"]) == {"8", "16", "32"}
        assert all(v["median"] > 0 for v in mode["markers_8_cameras"].values())
        assert {"exponent_fit", "exponent_largest", "growth"} <= set(mode["markers_fit"])
    ani = result["peers"]["aniposelib"]
    assert "one_frame_set" in ani
    assert "skipped" in ani or "speedup" in ani["one_frame_set"]
    assert result["memory"]["samples"] >= 2
    assert result["machine"]["cores"] >= 1
    md = (out / "bench.md").read_text()
    assert "| figure | target | measured | verdict |" in md
    assert "| case | mode nview | mode paper |" in md  # the scaling table, both modes side by side
    assert "200 markers, 8 cameras" in md
    for row in (
        "live replay 240 fps, 8 cameras",
        "live replay 240 fps, 16 cameras",
        "overload:",
        "start-up:",
        "QTM RT (qtm-rt 3.1.0, 3D + 6D)",
    ):
        assert row in md, row
    assert "detection, one 752×480 frame" in md
    assert "load average" in proc.stdout


def test_bench_outside_a_source_checkout_says_so_in_one_line(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.setattr(cli.commands.bench, "CHECKOUT", tmp_path)  # an install without bench/ beside cli/
    assert main(["bench", "--smoke", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "needs a source checkout" in err, err
    assert not (tmp_path / "out").exists()
