"""Exports read back by independent readers and compared with the MCAP they came from: TRC through OpenSim's
own reader (PyPI `opensim`, when it installs) and against OpenSim's writer's layout, C3D through ezc3d and the
pure-Python `c3d` package, CSV through the `csv` module."""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np
import pytest

from appliance.export import export_recording
from appliance.recording import RecordingReader, RecordingWriter, record_frame_set
from cli.main import main
from mvcap.messages import FusedFrame, MarkerClass
from mvcap.presets import make_preset

LABELS = ["A", "B,comma", "C"]


def _hand_take(path: Path, frames: int = 12) -> Path:
    """Three markers at 100 Hz: A measured, B a gap except every third frame, C measured on even frames and
    predicted (class 3) on odd ones; the last marker is a gap in some rows."""
    w = RecordingWriter(path, make_preset("paper"), LABELS, 14.0, {"rate_hz": 100.0})
    for k in range(frames):
        b = [2.0 * k, -3.0, 500.0] if k % 3 == 0 else [np.nan] * 3
        c = [5.0, 6.0 + k, 7.0] if k % 4 != 3 else [np.nan] * 3
        p = np.array([[k + 0.125, 1.0, 1000.0], b, c])
        cls = np.array([1, 1 if k % 3 == 0 else 0, 3 if k % 2 else 1], dtype=np.int8)
        z = np.zeros((3, 3))
        f = FusedFrame(
            k, np.arange(3), tuple(LABELS), p, z, z, z, cls, np.array([3, 2, 2], dtype=np.int16),
            residual_px=np.array([0.35, 0.5 if k % 3 == 0 else np.nan, 0.0 if k % 2 else 1.25]),
            camera_mask=np.array([0b1011, 0b11 if k % 3 == 0 else 0, 0b110]),
        )  # fmt: skip
        record_frame_set(w, k * 10_000_000, f, [], [], {})
    w.close()
    return path


def _mcap_points(path: Path, include_predicted: bool = False) -> np.ndarray:
    """(F, n, 3) mm straight from the MCAP's /fusion/tracks, one column per marker id in id order (rows vary in
    number with `nview`), NaN where a marker has no position (or a prediction, unless `include_predicted`)."""
    fused = list(RecordingReader(path).fused())
    ids = sorted({int(i) for f in fused for i in f.ids.tolist()})
    out = np.full((len(fused), len(ids), 3), np.nan)
    for r, f in enumerate(fused):
        for row, i in enumerate(f.ids.tolist()):
            if include_predicted or f.marker_class[row] != MarkerClass.PREDICTED:
                out[r, ids.index(int(i))] = f.p_mm[row]
    return out


# -- TRC ---------------------------------------------------------------------------------------------------
def test_trc_has_opensim_writers_layout_with_the_trailing_tab(tmp_path: Path) -> None:
    src = _hand_take(tmp_path / "t.mcap")
    export_recording(src, "trc", tmp_path / "t.trc")
    lines = (tmp_path / "t.trc").read_text().split("\n")
    assert lines[3] == "Frame#\tTime\tA\t\t\tB,comma\t\t\tC\t\t\t"
    assert lines[4] == "\t\tX1\tY1\tZ1\tX2\tY2\tZ2\tX3\tY3\tZ3\t"
    rows = [line for line in lines[6:] if line]
    assert len(rows) == 12
    for row in rows:  # every row: frame, time, 9 cells, each cell ended by a tab (also a gap's)
        assert row.endswith("\t") and row.count("\t") == 2 + 9
    assert rows[3].endswith("\t\t\t\t")  # frame 3: the last marker (C) is a gap


def test_trc_reads_in_opensim_and_equals_the_mcap(tmp_path: Path) -> None:
    osim = pytest.importorskip("opensim")
    src = tmp_path / "walk.mcap"
    assert main(["simulate", "--scene", "walk", "--rig", "paper", "--frames", "60", "--out", str(src)]) == 0
    export_recording(src, "trc", tmp_path / "walk.trc")
    table = osim.TimeSeriesTableVec3(str(tmp_path / "walk.trc"))
    mcap = _mcap_points(src)
    assert table.getNumRows() == mcap.shape[0] and table.getNumColumns() == mcap.shape[1]
    got = np.array(
        [
            [list(table.getRowAtIndex(r)[c].to_numpy()) for c in range(mcap.shape[1])]
            for r in range(mcap.shape[0])
        ]
    )
    assert np.array_equal(np.isnan(got), np.isnan(mcap))
    np.testing.assert_allclose(got[~np.isnan(got)], mcap[~np.isnan(mcap)], atol=5e-4)
    assert any(np.isnan(mcap[r, -1, 0]) for r in range(mcap.shape[0]))  # rows ending with a gap were read

    export_recording(src, "trc", tmp_path / "walk_y.trc", up="y")
    table_y = osim.TimeSeriesTableVec3(str(tmp_path / "walk_y.trc"))
    r, c = np.argwhere(~np.isnan(mcap[:, :, 0]))[0]
    x, y, z = mcap[r, c]
    np.testing.assert_allclose(table_y.getRowAtIndex(int(r))[int(c)].to_numpy(), [x, z, -y], atol=5e-4)


def test_up_axis_rotations_are_proper() -> None:
    from appliance.export import _up_rotation

    for src in "xyz":
        for dst in "xyz":
            r = _up_rotation(src, dst)
            assert np.allclose(r @ r.T, np.eye(3)) and np.isclose(np.linalg.det(r), 1.0)
            up = np.zeros(3)
            up["xyz".index(src)] = 1.0
            assert np.allclose(r @ up, np.eye(3)["xyz".index(dst)])


# -- C3D ---------------------------------------------------------------------------------------------------
def _expected_residual_mm(src: Path) -> tuple[np.ndarray, np.ndarray]:
    """(F, n) residual in mm and camera mask of every sample, from the MCAP's fused frames and rig."""
    from appliance.residuals import marker_residual_mm

    reader = RecordingReader(src)
    rig = reader.rig()
    assert rig is not None
    fused = list(reader.fused())
    return np.stack([marker_residual_mm(f, rig) for f in fused]), np.stack([f.camera_mask for f in fused])


@pytest.mark.filterwarnings("ignore:No analog data found:UserWarning")
def test_c3d_through_ezc3d_and_the_c3d_package(tmp_path: Path) -> None:
    import c3d
    import ezc3d

    src = _hand_take(tmp_path / "t.mcap")
    export_recording(src, "c3d", tmp_path / "t.c3d", include_predicted=True)
    mcap = _mcap_points(src, include_predicted=True)  # (F, n, 3)
    gap = np.isnan(mcap[:, :, 0])
    classes = np.stack([f.marker_class for f in RecordingReader(src).fused()])
    predicted = (classes == MarkerClass.PREDICTED) & ~gap
    residual_mm, camera_mask = _expected_residual_mm(src)
    measured = ~gap & ~predicted & np.isfinite(residual_mm)
    assert measured.sum() >= 12 and np.all(residual_mm[measured] > 0.5)  # mm: px x depth / f, not px

    e = ezc3d.c3d(str(tmp_path / "t.c3d"))
    assert e["parameters"]["POINT"]["LABELS"]["value"] == LABELS
    assert e["parameters"]["POINT"]["UNITS"]["value"] == ["mm"]
    assert e["parameters"]["POINT"]["SCALE"]["value"][0] < 0  # float points
    pts = e["data"]["points"][:3].transpose(2, 1, 0)
    assert np.array_equal(np.isnan(pts[:, :, 0]), gap)
    np.testing.assert_allclose(pts[~gap], mcap[~gap], atol=1e-4)
    res = e["data"]["meta_points"]["residuals"][0].T  # (F, n)
    assert np.all(res[gap] < 0)  # gaps invalid
    # (ezc3d 1.7 reads a float file's residual and camera bytes swapped, pyomeca/ezc3d#386: the values are
    # checked with the `c3d` package, which reads them as the standard lays them out)

    with open(tmp_path / "t.c3d", "rb") as fh:
        reader = c3d.Reader(fh)
        assert [str(label).strip() for label in reader.point_labels] == LABELS
        scale_mm = abs(reader.point_scale)
        frames = [p for _, p, _ in reader.read_frames()]
    got = np.stack(frames)  # (F, n, 5): x, y, z, residual (mm), cameras (bits 0-6 = cameras 1-7)
    assert np.array_equal(got[:, :, 3] < 0, gap)  # gaps invalid
    np.testing.assert_allclose(got[:, :, :3][~gap], mcap[~gap], atol=1e-4)
    assert np.all(got[:, :, 3][predicted] == 0.0)  # predictions: computed
    np.testing.assert_allclose(got[:, :, 3][measured], residual_mm[measured], atol=scale_mm / 2 + 1e-6)
    assert got[:, :, 4][measured].astype(int).tolist() == camera_mask[measured].tolist()
    assert got[0, 0, 4] == 0b1011  # marker A: cameras 1, 2 and 4 (rig cameras 0, 1, 3)


# -- CSV ---------------------------------------------------------------------------------------------------
def test_csv_round_trips_through_the_csv_module(tmp_path: Path) -> None:
    src = _hand_take(tmp_path / "t.mcap")
    export_recording(src, "csv", tmp_path / "t.csv")
    with open(tmp_path / "t.csv", newline="") as fh:
        rows = list(csv.reader(fh))
    head, body = rows[0], rows[1:]
    assert head[:5] == ["frame", "time_s", "A_x_mm", "A_y_mm", "A_z_mm"]
    assert "B,comma_x_mm" in head  # a label with a comma stays one column
    mcap = _mcap_points(src)
    assert len(body) == mcap.shape[0]
    for k, row in enumerate(body):
        assert int(row[0]) == k and float(row[1]) == pytest.approx(k / 100.0)
        cells = np.array([float(v) if v else np.nan for v in row[2 : 2 + 9]]).reshape(3, 3)
        assert np.array_equal(np.isnan(cells), np.isnan(mcap[k]))
        np.testing.assert_allclose(cells[~np.isnan(cells)], mcap[k][~np.isnan(mcap[k])], atol=5e-4)
