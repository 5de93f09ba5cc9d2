"""MCAP recordings: round trip of every channel, crash recovery, and exports that read back with ezc3d."""

from __future__ import annotations

import json
import os
from dataclasses import replace
from pathlib import Path

import ezc3d
import numpy as np
import pytest

from appliance.capture import FrameSetStats
from appliance.export import export_recording
from appliance.offline import run_offline
from appliance.pipeline import LiveFrame
from appliance.recording import RecordingReader, RecordingWriter, record_frame_set, recover
from appliance.takes import TakeRecorder, TakeStore
from mvcap.messages import Blobs2D, FusedFrame, MarkerClass
from mvcap.presets import make_preset


def _fused(k: int) -> FusedFrame:
    p = np.array([[k * 1.0, 0.0, 1000.0], [np.nan, np.nan, np.nan]])
    cls = np.array([MarkerClass.SUBSYSTEM, 0], dtype=np.int8)
    if k % 5 == 4:
        cls[0] = MarkerClass.PREDICTED
    z = np.zeros((2, 3))
    return FusedFrame(k, np.arange(2), ("A", "B"), p, z, z, z, cls, np.array([2, 0], dtype=np.int16))


def _write(path: Path, n: int, chunk_bytes: int = 512 * 1024) -> RecordingWriter:
    rig = make_preset("paper")
    w = RecordingWriter(path, rig, ["A", "B"], 25.0, {"rate_hz": 100.0}, chunk_bytes=chunk_bytes)
    for k in range(n):
        t_ns = k * 10_000_000
        record_frame_set(w, t_ns, _fused(k), [Blobs2D(0, k, t_ns, np.array([[1.0, 2.0]]))], [], {})
    return w


def _times(path: Path) -> dict[str, list[tuple[int, int, int]]]:
    """(frame index, log_time, publish_time) of every message, by topic, in file order."""
    from mcap.reader import make_reader

    out: dict[str, list[tuple[int, int, int]]] = {}
    with open(path, "rb") as f:
        for _s, ch, m in make_reader(f).iter_messages(log_time_order=False):
            if ch.message_encoding != "json":  # the Foxglove channels (protobuf): tests/test_foxglove.py
                continue
            d = json.loads(m.data)
            out.setdefault(ch.topic, []).append((d["frame_index"], m.log_time, m.publish_time))
    return out


def test_round_trip_keeps_rig_labels_blobs_and_fused(tmp_path: Path) -> None:
    path = tmp_path / "take.mcap"
    _write(path, 20).close()
    r = RecordingReader(path)
    assert r.labels == ("A", "B") and r.meta["rate_hz"] == 100.0
    rig = r.rig()
    assert rig is not None and len(rig.cameras) == 8 and rig.pairs == make_preset("paper").pairs
    assert r.channel_counts() == {"/cameras/a/blobs": 20, "/fusion/tracks": 20, "/timing/frameset": 20}
    frames = [f for f, _ in r.blobs_by_frame()]
    assert frames == list(range(20))
    fused = list(r.fused())
    assert fused[3].p_mm[0, 0] == 3.0 and np.isnan(fused[3].p_mm[1, 0])


def test_recover_after_kill_loses_at_most_the_open_chunk(tmp_path: Path) -> None:
    path = tmp_path / "cut.mcap"
    w = _write(path, 400, chunk_bytes=4096)  # never closed: like a SIGKILL, no summary, no footer
    size = os.path.getsize(path)
    with open(path, "r+b") as f:  # and the last write torn in half
        f.truncate(size - 100)
    with pytest.raises(Exception, match="recover"):
        RecordingReader(path)
    saved = recover(path, tmp_path / "fixed.mcap")
    assert saved >= 3 * 400 - 3 * 60  # chunks of ~4 kB hold ~60 frames' messages at most
    r = RecordingReader(tmp_path / "fixed.mcap")
    assert r.rig() is not None and r.labels == ("A", "B")
    assert len(list(r.fused())) >= 340
    del w


def test_c3d_export_has_gaps_not_zeros_and_the_rate(tmp_path: Path) -> None:
    path = tmp_path / "take.mcap"
    _write(path, 10).close()
    export_recording(path, "c3d", tmp_path / "t.c3d")
    c = ezc3d.c3d(str(tmp_path / "t.c3d"))
    pts = c["data"]["points"]
    assert c["parameters"]["POINT"]["RATE"]["value"][0] == 100.0
    assert list(c["parameters"]["POINT"]["LABELS"]["value"]) == ["A", "B"]
    assert np.isnan(pts[0, 1]).all()  # marker B never acquired: a gap
    assert np.isnan(pts[0, 0, 4]) and pts[0, 0, 3] == 3.0  # frame 4 predicted: a gap unless asked
    export_recording(path, "c3d", tmp_path / "p.c3d", include_predicted=True)
    assert ezc3d.c3d(str(tmp_path / "p.c3d"))["data"]["points"][0, 0, 4] == 4.0


def test_trc_and_csv_exports(tmp_path: Path) -> None:
    path = tmp_path / "take.mcap"
    _write(path, 5).close()
    export_recording(path, "trc", tmp_path / "t.trc")
    lines = (tmp_path / "t.trc").read_text().splitlines()
    assert lines[2].split("\t")[:5] == ["100", "100", "5", "2", "mm"]
    assert lines[7].split("\t")[2:5] == ["1.000", "0.000", "1000.000"]
    export_recording(path, "csv", tmp_path / "t.csv")
    rows = (tmp_path / "t.csv").read_text().splitlines()
    assert rows[0].startswith("frame,time_s,A_x_mm") and rows[2].split(",")[2] == "1.000"


def test_live_and_offline_frame_sets_share_one_time_rule(tmp_path: Path) -> None:
    """log_time = the frame set's sensor time on the epoch clock (one offset per file, dating the take when it
    was written) on every channel; publish_time = the sensor time itself (a blob's own camera time)."""
    import time

    rig = make_preset("paper")
    written_ns = time.time_ns()
    store = TakeStore(tmp_path)
    recorder = TakeRecorder(
        store,
        {"id": "live"},
        lambda path: RecordingWriter(path, rig, ["A", "B"], 25.0, {"rate_hz": 100.0}),
        local_tracks=False,
    )
    recorder.start()
    for k in range(3):
        t_set = 1_000_000_000 + k * 10_000_000
        stamps = {
            "exposure": t_set,
            "grab": t_set + 900_000,
            "detected": t_set + 1_000_000,
            "fused": t_set + 2_000_000,
        }
        blobs = tuple(Blobs2D(c, k, t_set + 7 * c, np.array([[1.0, 2.0]])) for c in (0, 1))
        fused = replace(_fused(k), timestamps_ns=stamps)
        stats: FrameSetStats = {"frame": k, "cameras": 2, "missing": [], "late": [], "spread_ns": 7,
                                "complete": True, "t_exposure_ns": t_set, "t_grab_ns": stamps["grab"]}  # fmt: skip
        recorder.submit(LiveFrame(fused, blobs, (), stats, stamps))
    recorder.stop()
    assert recorder.state == "finished" and recorder.stats.frames == 3
    times = _times(store.mcap_path("live"))
    offset = RecordingReader(store.mcap_path("live")).epoch_offset_ns
    assert offset is not None
    assert written_ns <= 1_000_000_000 + offset <= time.time_ns()  # the first set is dated when written
    for topic in ("/timing/frameset", "/fusion/tracks", "/cameras/a/blobs", "/cameras/b/blobs"):
        assert [(k, log - offset) for k, log, _ in times[topic]] == [
            (k, 1_000_000_000 + k * 10_000_000) for k in range(3)
        ]
    assert [pub - (log - offset) for _, log, pub in times["/cameras/b/blobs"]] == [7, 7, 7]
    assert all(pub == log - offset for _, log, pub in times["/fusion/tracks"] + times["/timing/frameset"])

    frames = [
        (k, [Blobs2D(c.id, k, k * 10_000_000, np.zeros((0, 2))) for c in rig.cameras]) for k in range(5)
    ]
    offline = tmp_path / "offline.mcap"
    assert run_offline(frames, rig, ["A", "B"], 100.0, offline, "nview", {}, {}) == 5
    times = _times(offline)
    offset = RecordingReader(offline).epoch_offset_ns
    assert offset is not None
    assert set(times) >= {"/timing/frameset", "/fusion/tracks", "/cameras/a/blobs"}
    for rows in times.values():
        assert [(log - offset, pub) for k, log, pub in rows] == [
            (k * 10_000_000, k * 10_000_000) for k, _, _ in rows
        ]
    assert [k for k, _, _ in times["/fusion/tracks"]] == list(range(5))
    framesets = list(RecordingReader(offline).framesets())
    assert [s["frame_index"] for s in framesets] == list(range(5)) and framesets[0]["t_sensor_ns"] == 0


def test_the_live_message_is_the_text_json_writes_for_its_markers() -> None:
    """`LiveFrame.to_json` writes the markers itself (fast): the text must be json.dumps' own, labels with
    quotes and non-ASCII included, an unlabelled ID named by its number, NaN rows left out."""
    rng = np.random.default_rng(3)
    p = rng.normal(0, 800, (5, 3))
    p[3] = np.nan
    v = rng.normal(0, 900, (5, 3))
    v[1, 2] = np.nan  # a velocity not known yet: 0
    cls = np.array([1, 2, 3, 0, 5], dtype=np.int8)
    fused = FusedFrame(7, np.array([4, 9, 11, 12, 30]), ('LK"NE', "épaule", "A"), p, v, v, v, cls,
                       np.ones(5, dtype=np.int16))  # fmt: skip
    stats: FrameSetStats = {"frame": 7, "cameras": 2, "missing": [1], "late": [], "spread_ns": 7,
                            "complete": False, "t_exposure_ns": 1, "t_grab_ns": 2}  # fmt: skip
    blobs = (Blobs2D(0, 7, 1, np.array([[1.234, 2.0]]), radius_px=np.array([1.5])),)
    for with_blobs in (False, True):
        live = LiveFrame(fused, blobs, (), stats, {"exposure": 1})
        text = live.to_json(with_blobs)
        expected: dict[str, object] = {
            "frame": 7,
            "markers": live.markers(),
            "bodies": [],
            "timestamps_ns": live.timestamps_ns,
            "set": {"cameras": 2, "missing": [1], "spread_ns": 7, "complete": False},
        }
        if with_blobs:
            expected["blobs"] = [{"camera": 0, "xy_px": [[1.23, 2.0]], "radius_px": [1.5]}]
        assert text == json.dumps(expected, separators=(",", ":"))
        assert [m["label"] for m in json.loads(text)["markers"]] == ['LK"NE', "épaule", "A", "30"]
