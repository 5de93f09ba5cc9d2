"""Identity on hard motion (issue 12): the hard scenes, n unknown, merged blobs, fast limbs, confidence, scoring."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from appliance.recording import RecordingReader
from bench.offline import moving_markers, ring_rig, synthetic_blobs
from cli.main import main
from fusion.scoring import cut_jumps, score_tracks
from fusion.tracker import Tracker
from mvcap.messages import Blobs2D, FusedFrame
from mvcap.world import get_scene


def _score(tmp_path: Path, recording: Path, truth: str) -> dict[str, float]:
    js = tmp_path / f"{recording.stem}.json"
    assert main(["evaluate", str(recording), "--truth", truth, "--json", str(js)]) == 0
    return dict(json.loads(js.read_text()))


def test_the_hard_scenes_reproduce_their_class() -> None:
    dense = get_scene("dense")
    p = dense.positions_mm[:200]
    d = np.linalg.norm(p[:, :, None] - p[:, None], axis=3)
    d[:, np.arange(51), np.arange(51)] = np.inf
    nearest = d.min(axis=2).min(axis=0)
    assert dense.n_markers == 51 and dense.marker_diameter_mm == 25.0
    assert nearest.min() >= 25.9 and np.count_nonzero(nearest <= 30.1) >= 26  # neighbours 26–30 mm apart
    fast = get_scene("fast")
    step = np.linalg.norm(np.diff(fast.positions_mm, axis=0), axis=2)
    assert 38.0 <= step.max() <= 45.0 and step.max() * fast.rate_hz > 13000.0  # ~40 mm a frame, > 13 m/s
    occ = get_scene("occlusion")
    absent = np.isnan(occ.positions_mm[:, :, 0]).sum(axis=0)
    assert absent.max() == 578 and np.count_nonzero(absent >= 100) == 10
    assert len(get_scene("occlusion:150").meta["absent"]) == 10  # type: ignore[arg-type]


def test_cut_jumps_scores_a_jumping_label_as_two_identities() -> None:
    f = np.arange(20.0)
    a = np.stack([f, np.zeros(20), np.zeros(20)], axis=1)
    b = a + np.array([0.0, 200.0, 0.0])
    truth = np.stack([a, b], axis=1)  # (20, 2, 3)
    truth[10:, 0], truth[10:, 1] = b[10:], a[10:]  # the vendor's labels swap at frame 10
    hyp = np.stack([a, b], axis=1)  # the tracker's do not
    assert score_tracks(hyp, truth).id_switches == 2
    cut = cut_jumps(truth, 30.0)
    assert cut.shape == (20, 4, 3)
    assert score_tracks(hyp, cut).id_switches == 0
    assert score_tracks(hyp, cut).idf1 == 0.5  # a hypothesis maps to one piece: cuts cap IDF1


def test_n_unknown_new_marker_new_id_and_no_id_is_reused() -> None:
    """No labels: markers are born with multi-camera support; one appearing mid-take gets a new ID, one that
    leaves dies after `max_lost_s` and its ID is never given to another marker."""
    rate = 100.0
    truth = moving_markers(6, 160, rate, seed=3)
    truth[:40, 5] = np.nan  # marker 5 walks in at frame 40
    truth[60:, 2] = np.nan  # marker 2 falls off at frame 60
    rig = ring_rig(6)
    tracker = Tracker(rig, [], mode="nview", rate_hz=rate, config={"max_lost_s": 0.3})
    owner: dict[int, set[int]] = {}
    n_rows = set()
    for f, blobs in enumerate(synthetic_blobs(rig, truth, rate)):
        out = tracker.step(blobs, f, round(f * 1e9 / rate))
        n_rows.add(len(out))
        ok = out.marker_class != 3
        for i, p in zip(out.ids[ok].tolist(), out.p_mm[ok], strict=True):
            d = np.linalg.norm(truth[f] - p, axis=1)
            owner.setdefault(i, set()).add(int(np.nanargmin(d)))
    assert len(n_rows) > 1  # the row count varies with the markers present
    assert all(len(m) == 1 for m in owner.values())  # one marker per ID, never reused
    assert sorted(next(iter(m)) for m in owner.values()) == list(range(6))  # each marker one ID
    assert 5 in {next(iter(m)) for i, m in owner.items() if i == max(owner)}  # the newcomer: the newest ID


def test_a_whole_merged_blob_makes_no_new_marker() -> None:
    """Three cameras see one blob the detector left whole but flagged merged: no marker is born from it; the same
    blob unflagged makes one."""
    rate = 100.0
    truth = moving_markers(1, 12, rate, seed=5)
    rig = ring_rig(4)
    for merged, expect in ((True, 0), (False, 1)):
        tracker = Tracker(rig, [], mode="nview", rate_hz=rate)
        out: FusedFrame | None = None
        for f, blobs in enumerate(synthetic_blobs(rig, truth, rate)):
            flagged = [
                Blobs2D(
                    b.camera_id,
                    b.frame_index,
                    b.t_ns,
                    b.xy_px,
                    area_px=np.full(len(b), 40.0),
                    radius_px=np.full(len(b), 3.6),
                    roundness=np.full(len(b), 0.62),
                    peak=np.full(len(b), 200.0),
                    merged=np.full(len(b), merged),
                )
                for b in blobs
            ]
            out = tracker.step(flagged, f, round(f * 1e9 / rate))
        assert out is not None and len(out) == expect


@pytest.mark.slow
def test_fast_limbs_keep_their_ids(tmp_path: Path) -> None:
    """Feet at ~14 m/s, 40 mm a frame (360 Hz): no ID switch (3 before the acceleration-scaled process noise)."""
    out = tmp_path / "fast.mcap"
    assert main(["simulate", "--scene", "fast", "--rig", "ring", "--frames", "300", "--out", str(out)]) == 0
    score = _score(tmp_path, out, "scene:fast")
    assert score["id_switches"] == 0
    assert score["idf1"] > 0.97
    assert score["rmse_mm"] < 1.0


@pytest.mark.slow
def test_long_occlusion_markers_come_back_under_their_own_ids(tmp_path: Path) -> None:
    """Ten markers absent for 100–578 frames each, n unknown: they come back under their own IDs."""
    out = tmp_path / "occ.mcap"
    args = ["simulate", "--scene", "occlusion", "--rig", "ring", "--frames", "720", "--out", str(out)]
    assert main(args) == 0
    score = _score(tmp_path, out, "scene:occlusion")
    assert score["id_switches"] == 0
    assert score["idf1"] > 0.98


@pytest.mark.slow
def test_dense_cluster_no_worse_than_measured(tmp_path: Path) -> None:
    """51 markers, 26 of them 26–30 mm from a neighbour (most blobs touch): the figures reached, not the target
    (issue 12 asks 0 switches and IDF1 ≥ 0.99; 13 switches, IDF1 0.940, 42 false positives on these 300
    frames; 19, 0.937 and 58 before merged blobs were shared by the predicted markers)."""
    out = tmp_path / "dense.mcap"
    assert main(["simulate", "--scene", "dense", "--rig", "ring", "--frames", "300", "--out", str(out)]) == 0
    score = _score(tmp_path, out, "scene:dense")
    assert score["idf1"] >= 0.935
    assert score["id_switches"] <= 15
    assert score["tracked_share"] >= 0.91
    assert score["false_positives"] <= 48
    assert score["rmse_mm"] <= 3.65  # 3.58 (3.60 before)


def test_fused_samples_carry_residual_and_cameras_and_c3d_writes_them(tmp_path: Path) -> None:
    import ezc3d

    rec = tmp_path / "walk.mcap"
    assert main(["simulate", "--scene", "walk", "--rig", "ring", "--frames", "30", "--out", str(rec)]) == 0
    frames = list(RecordingReader(rec).fused())
    last = frames[-1]
    measured = last.marker_class != 3
    assert len(last) > 15
    assert (last.residual_px[measured] > 0).all() and (last.residual_px[measured] < 1.0).all()
    assert all(bin(int(m)).count("1") >= 2 for m in last.camera_mask[measured])
    again = FusedFrame.from_dict(last.to_dict())
    np.testing.assert_array_equal(again.camera_mask, last.camera_mask)
    np.testing.assert_allclose(again.residual_px, last.residual_px, atol=1e-4)
    c3d = tmp_path / "walk.c3d"
    assert main(["export", str(rec), "--format", "c3d", "--out", str(c3d)]) == 0
    c = ezc3d.c3d(str(c3d))
    res = c["data"]["meta_points"]["residuals"][0]  # (n, F)
    pts = c["data"]["points"][:3]
    gap = np.isnan(pts[0])
    assert (res[gap] == -1).all()
    assert (res[~gap] > 0).mean() > 0.9  # measured samples: their reprojection residual
    assert c["data"]["meta_points"]["camera_masks"][:, ~gap].any(axis=0).mean() > 0.9


def test_two_views_of_small_split_halves_make_no_ghost_marker() -> None:
    """Two touching markers a few pixels across: the detector splits their blob into halves that are neither
    marker's centroid. Paired across two cameras, such halves cross at a ghost a marker's width off, which no
    third camera checks (cmu85_ring had 247 false samples from them): no ID is born from it. The same two-view
    point from well-resolved halves (a large blob's) is a marker and gets an ID."""
    rate = 100.0
    n_frames = 40
    truth = moving_markers(1, n_frames, rate, seed=5)
    ghost = truth[:, 0] + np.array([30.0, 0.0, 0.0])  # seen in cameras 0 and 1 only
    rig = ring_rig(5)
    for half_area_px, expect in ((4.0, 1), (40.0, 2)):
        tracker = Tracker(rig, [], mode="nview", rate_hz=rate)
        ids: set[int] = set()
        blob_sets = synthetic_blobs(rig, truth, rate)
        for f, blobs in enumerate(blob_sets):
            frame = []
            for b in blobs:
                if b.camera_id > 1:
                    frame.append(b)
                    continue
                xy = np.vstack([b.xy_px, rig.cameras[b.camera_id].project(ghost[f : f + 1])])
                n = len(xy)
                frame.append(
                    Blobs2D(
                        b.camera_id,
                        b.frame_index,
                        b.t_ns,
                        xy,
                        area_px=np.full(n, half_area_px),
                        radius_px=np.full(n, 1.2),
                        roundness=np.full(n, 0.47),  # a split's halves keep the double's roundness
                        peak=np.full(n, 200.0),
                        merged=np.ones(n, dtype=bool),
                    )
                )
            out = tracker.step(frame, f, round(f * 1e9 / rate))
            ids.update(out.ids[out.marker_class != 3].tolist())
        assert len(ids) == expect, half_area_px


def test_two_markers_in_one_merged_blob_are_both_measured_by_their_predictions() -> None:
    """Two markers 40 mm apart: two cameras see one merged blob for both, one camera sees them apart and the
    fourth sees neither. The merged blob is explained by both predicted markers (split by their predictions),
    so the second stays measured, close to its truth; without the share it has one view and only coasts."""
    rate = 100.0
    n_frames = 40
    a = moving_markers(1, n_frames, rate, seed=2)[:, 0]
    truth = np.stack([a, a + np.array([0.0, 0.0, 40.0])], axis=1)  # (F, 2, 3)
    rig = ring_rig(4)
    for share, expect_measured in ((0.5, True), (0.0, False)):
        tracker = Tracker(rig, [], mode="nview", rate_hz=rate, config={"merged_share": share})
        errors, measured = [], []
        for f, blobs in enumerate(synthetic_blobs(rig, truth, rate, noise_px=0.05)):
            frame = []
            for b in blobs:
                if (
                    f < 10 or b.camera_id == 2
                ):  # apart in every camera while the markers are born, then in one
                    frame.append(b)
                    continue
                if b.camera_id == 3:  # sees neither
                    frame.append(Blobs2D(b.camera_id, b.frame_index, b.t_ns, np.zeros((0, 2))))
                    continue
                uv = rig.cameras[b.camera_id].project(truth[f])
                sep = float(np.linalg.norm(uv[0] - uv[1]))
                frame.append(
                    Blobs2D(
                        b.camera_id,
                        b.frame_index,
                        b.t_ns,
                        uv.mean(axis=0, keepdims=True),
                        area_px=np.array([np.pi * (1.5 * sep) ** 2]),
                        radius_px=np.array([1.5 * sep]),
                        roundness=np.array([0.62]),  # left whole: one centroid for both
                        peak=np.array([220.0]),
                        merged=np.array([True]),
                    )
                )
            out = tracker.step(frame, f, round(f * 1e9 / rate))
            if f >= 15:
                rows = out.marker_class != 3
                d = np.linalg.norm(out.p_mm[rows][:, None] - truth[f][None], axis=2)  # (rows, 2)
                got = d.min(axis=0)
                measured.append(got[1] < 5.0)
                errors.append(got[1])
        if expect_measured:
            assert all(measured) and float(np.max(errors)) < 1.5
            assert tracker.mode.stats()["measured"] == 2
        else:
            assert not any(measured)


@pytest.mark.parametrize("rescue", [True, False])
def test_a_newborn_keeps_its_marker_when_a_wrong_two_view_fix_pulls_it_away(
    tmp_path: Path, rescue: bool
) -> None:
    """The paper scene at 30 fps: a marker born at rest with a wide velocity gate next frame takes a wrong
    two-view pairing 130 mm off, while its own blobs in ≥ 3 cameras go free; the point more cameras support,
    near its prediction, wins back (it was re-born under 4 IDs in frames 4–10: 4 switches). Without that
    rescue, a switch comes back."""
    rec = tmp_path / "paper.mcap"
    assert main(["simulate", "--scene", "paper", "--rig", "paper", "--frames", "14", "--out", str(rec)]) == 0
    out = tmp_path / "paper_nview.mcap"
    option = f"rescue_two_view={str(rescue).lower()}"
    assert main(["process", "--detections", str(rec), "--option", option, "--out", str(out)]) == 0
    switches = _score(tmp_path, out, "scene:paper")["id_switches"]
    assert switches == 0 if rescue else switches >= 1
