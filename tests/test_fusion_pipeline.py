"""End to end through the CLI: mock cameras → detection → subsystems → fusion → MCAP → evaluate; and real BTS data."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from appliance.export import fused_arrays
from cli.main import main
from mvcap.world import get_scene

DATA = Path(__file__).parent / "data"


@pytest.mark.slow
def test_paper_scene_keeps_the_tracked_marker_id_through_the_occlusion(tmp_path: Path) -> None:
    out = tmp_path / "paper.mcap"
    argv = [
        "simulate",
        "--scene",
        "paper",
        "--rig",
        "paper",
        "--frames",
        "40",
        "--mode",
        "paper",
        "--out",
        str(out),
    ]
    assert main(argv) == 0
    scene = get_scene("paper")
    j = scene.labels.index("STRN")
    frames, points, _cls, _, _ = fused_arrays(out, include_predicted=True)
    dist = np.linalg.norm(points - scene.positions_mm[frames, j][:, None], axis=2)
    ids = np.nanargmin(dist, axis=1)
    assert np.nanmin(dist, axis=1).max() < 10.0  # tracked in every frame, 15–33 included
    assert ids[14] == ids[33] == ids[39]  # Table III: the same global ID when it reappears in a, c, h


def test_walk_on_ring_rig_tracks_and_scores(tmp_path: Path) -> None:
    out, js = tmp_path / "walk.mcap", tmp_path / "score.json"
    assert main(["simulate", "--scene", "walk", "--rig", "ring", "--frames", "120", "--out", str(out)]) == 0
    assert main(["evaluate", str(out), "--truth", "scene:walk", "--json", str(js)]) == 0
    score = json.loads(js.read_text())
    assert score["median_mm"] < 2.0
    assert score["tracked_share"] > 0.85
    assert score["idf1"] > 0.85


def test_bts_real_blobs_process_and_evaluate_against_vendor_tracks(tmp_path: Path) -> None:
    out, js = tmp_path / "bts.mcap", tmp_path / "score.json"
    d = DATA / "bts_gait9"
    args = [
        "process",
        "--detections",
        str(d / "detections_2d.npz"),
        "--calibration",
        str(d / "calibration.json"),
    ]
    assert main([*args, "--out", str(out)]) == 0
    assert main(["evaluate", str(out), "--truth", str(d / "tracks_3d.npz"), "--json", str(js)]) == 0
    score = json.loads(js.read_text())
    assert score["frames"] == 150
    assert score["median_mm"] < 5.0  # two-view cross lines: the vendor is within a few mm
    assert score["tracked_share"] > 0.6


def test_process_retracks_an_mcap_recording(tmp_path: Path) -> None:
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    assert main(["simulate", "--scene", "walk", "--rig", "paper", "--frames", "30", "--out", str(first)]) == 0
    assert main(["process", "--detections", str(first), "--out", str(second)]) == 0
    fa, pa, _, _, _ = fused_arrays(first, True)
    fb, pb, _, _, _ = fused_arrays(second, True)
    np.testing.assert_array_equal(fa, fb)
    np.testing.assert_allclose(pa, pb, atol=0.02, equal_nan=True)  # same result (blobs stored to 1e-4 px)


def test_process_without_markers_or_rate_names_the_argument(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    npz = tmp_path / "d.npz"
    np.savez(npz, frame=np.zeros(1, int), cam=np.zeros(1, int), xy=np.zeros((1, 2)))
    cal = DATA / "bts_gait9" / "calibration.json"
    args = ["process", "--detections", str(npz), "--calibration", str(cal), "--out", str(tmp_path / "x.mcap")]
    code = main([*args, "--mode", "paper"])  # paper needs n; nview tracks an unknown n (issue 12)
    assert code == 2
    assert "--markers" in capsys.readouterr().err
