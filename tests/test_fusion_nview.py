"""The `nview` fusion mode against the `paper` mode on the same data, through the CLI and the real code."""

from __future__ import annotations

import json
from pathlib import Path
from typing import cast

import numpy as np
import pytest

import fusion.nview.births
import fusion.nview.candidates
import fusion.nview.gating
from appliance.export import fused_arrays
from appliance.recording import TOPIC_FUSED, RecordingReader
from bench.offline import moving_markers, ring_rig, synthetic_blobs
from cli.main import main
from fusion.modes import BlobFusionMode, get_mode, mode_names
from fusion.nview.candidates import multi_pair_points, pair_candidates
from fusion.nview.views import consistent, triangulate_views
from fusion.subsystem import Subsystem
from fusion.tracker import Tracker
from mvcap.errors import ConfigError
from mvcap.geometry import CameraStack, Rig
from mvcap.messages import Blobs2D, MarkerClass
from mvcap.presets import make_preset
from mvcap.world import get_scene

DATA = Path(__file__).parent / "data"
BTS = DATA / "bts_gait9"


def _score(tmp_path: Path, recording: Path, truth: str) -> dict[str, float]:
    js = tmp_path / f"{recording.stem}.json"
    assert main(["evaluate", str(recording), "--truth", truth, "--json", str(js)]) == 0
    return dict(json.loads(js.read_text()))


@pytest.mark.slow
def test_walk_with_ghost_blobs_keeps_every_identity(tmp_path: Path) -> None:
    out = tmp_path / "walk.mcap"
    args = ["simulate", "--scene", "walk", "--rig", "ring", "--frames", "120", "--ghosts", "2"]
    assert main([*args, "--mode", "nview", "--out", str(out)]) == 0
    score = _score(tmp_path, out, "scene:walk")
    assert score["id_switches"] == 0
    assert score["false_positives"] < 0.01 * score["output_samples"]  # ghost blobs do not become markers
    assert score["tracked_share"] > 0.94
    assert score["median_mm"] < 1.0


@pytest.mark.slow
@pytest.mark.parametrize("rig", ["paper", "ring"])
def test_walk_600_frames_with_ghosts_no_id_switch(tmp_path: Path, rig: str) -> None:
    """Issue 3: on the paper rig (8 cameras on a 150° arc) the back markers vanish for up to 2 s while the actor
    walks his circle; each must come back under its own ID (its rigid partners vouch for it)."""
    out = tmp_path / f"walk_{rig}.mcap"
    args = [
        "simulate",
        "--scene",
        "walk",
        "--rig",
        rig,
        "--frames",
        "600",
        "--ghosts",
        "2",
        "--mode",
        "nview",
    ]
    assert main([*args, "--out", str(out)]) == 0
    score = _score(tmp_path, out, "scene:walk")
    assert score["id_switches"] == 0
    assert score["idf1"] > 0.9


@pytest.mark.slow
def test_back_markers_come_back_under_their_own_ids(tmp_path: Path) -> None:
    """The paper rig, frames 180–420 of walk: markers lost for 1–2 s behind the actor are re-identified."""
    out = tmp_path / "walk_paper.mcap"
    args = ["simulate", "--scene", "walk", "--rig", "paper", "--start", "180", "--frames", "240"]
    assert main([*args, "--ghosts", "2", "--mode", "nview", "--out", str(out)]) == 0
    score = _score(tmp_path, out, "scene:walk")
    assert score["id_switches"] == 0
    assert score["idf1"] > 0.9  # 4 switches and 0.888 before the marker-set re-identification


@pytest.mark.slow
def test_real_bts_slice_fewer_ghosts_and_no_worse_identity_than_paper(tmp_path: Path) -> None:
    scores = {}
    for mode in ("paper", "nview"):
        out = tmp_path / f"bts_{mode}.mcap"
        args = ["process", "--detections", str(BTS / "detections_2d.npz")]
        args += ["--calibration", str(BTS / "calibration.json"), "--mode", mode, "--out", str(out)]
        assert main(args) == 0
        scores[mode] = _score(tmp_path, out, str(BTS / "tracks_3d.npz"))
    paper, nview = scores["paper"], scores["nview"]
    assert nview["false_positives"] < 0.7 * paper["false_positives"]
    assert nview["idf1"] >= paper["idf1"]
    assert nview["id_switches"] <= paper["id_switches"]
    assert nview["tracked_share"] > 0.8


def test_paper_scene_keeps_the_marker_id_through_the_occlusion(tmp_path: Path) -> None:
    out = tmp_path / "paper.mcap"
    args = ["simulate", "--scene", "paper", "--rig", "paper", "--frames", "40", "--mode", "nview"]
    assert main([*args, "--out", str(out)]) == 0
    scene = get_scene("paper")
    j = scene.labels.index("STRN")
    frames, points, _cls, _, _ = fused_arrays(out, include_predicted=True)
    # Frame 0 outputs nothing: a new identity needs `confirm_frames` = 2 frames in a row.
    dist = np.linalg.norm(points[1:] - scene.positions_mm[frames[1:], j][:, None], axis=2)
    ids = np.nanargmin(dist, axis=1)
    assert np.nanmin(dist, axis=1).max() < 10.0  # tracked from frame 1 on, 15–33 (lost in a, c, h) included
    assert ids[0] == ids[13] == ids[32] == ids[38]  # Table III: the same global ID all along


def test_a_wrong_blob_in_one_camera_is_rejected_not_averaged_in() -> None:
    rig = make_preset("ring")
    cams = CameraStack.of(rig.cameras)
    X = np.array([[100.0, -50.0, 900.0]])
    uv, _, _ = cams.project(X)
    uv = uv.transpose(1, 0, 2).copy()  # (1, C, 2)
    uv[0, 3] += (25.0, -10.0)  # camera 3 saw another blob
    used = np.ones((1, len(rig.cameras)), dtype=bool)
    w = np.full(used.shape, 1 / 0.3**2)
    thr = np.full(used.shape, 1.5)
    res = triangulate_views(cams, uv, used, w, thr, min_keep=2)
    assert not res.used[0, 3]
    assert consistent(res, thr, 2)[0]
    np.testing.assert_allclose(res.X[0], X[0], atol=1e-6)


def _walk_blobs(rig: Rig, frame: int) -> list[Blobs2D]:
    p = get_scene("walk").positions_mm[frame]
    out = []
    for cam in rig.cameras:
        uv = cam.project(p)
        out.append(Blobs2D(cam.id, frame, 0, uv[(cam.in_image(uv) & (cam.depth_mm(p) > 0))]))
    return out


def test_nview_runs_no_subsystems_and_records_no_local_tracks(tmp_path: Path) -> None:
    """nview fuses from every camera's blobs (`uses_local_tracks = False`): a take has blobs and fused markers,
    no local tracks; `paper` still records its subsystems' local tracks."""
    counts = {}
    for mode in ("nview", "paper"):
        out = tmp_path / f"{mode}.mcap"
        args = ["simulate", "--scene", "walk", "--rig", "ring", "--frames", "5", "--mode", mode]
        assert main([*args, "--out", str(out)]) == 0
        counts[mode] = RecordingReader(out).channel_counts()
    local = {m: sum(n for t, n in c.items() if t.startswith("/subsystems/")) for m, c in counts.items()}
    assert local["nview"] == 0 < local["paper"]
    assert counts["nview"][TOPIC_FUSED] == 5
    tracker = Tracker(make_preset("ring"), ["M0"], mode="nview", rate_hz=100.0)
    assert tracker.subsystems == [] and tracker.last_local_tracks == []


def test_subsystems_get_the_global_ids_back() -> None:
    """Step 9, for a caller that passes local tracks: after a few frames every binocular subsystem names its
    local tracks by the fused markers' IDs."""
    scene = get_scene("walk")
    rig = make_preset("ring")
    mode = get_mode("nview", rig=rig, labels=[f"M{i}" for i in range(scene.n_markers)], rate_hz=scene.rate_hz)
    subsystems = [Subsystem(i, rig, pair) for i, pair in enumerate(rig.pairs)]
    for f in range(6):
        blobs = _walk_blobs(rig, f)
        norm = [cam.undistort(b.xy_px) for cam, b in zip(rig.cameras, blobs, strict=True)]
        local = [s.step(blobs[a], blobs[b], f, 0) for s, (a, b) in zip(subsystems, rig.pairs, strict=True)]
        fused, feedback = cast(BlobFusionMode, mode).fuse(local, f, 0, blobs=blobs, norm=norm)
        for s, fb in zip(subsystems, feedback, strict=True):
            s.apply_feedback(fb)
    assert np.isfinite(fused.p_mm[:, 0]).sum() == scene.n_markers
    named = np.concatenate([t.global_id for t in local])  # the IDs fed back in the frames before
    assert (named >= 0).mean() > 0.9


def test_registry_and_unknown_option() -> None:
    assert {"paper", "nview"} <= set(mode_names())
    with pytest.raises(ConfigError, match="gate_chi"):
        get_mode("nview", rig=make_preset("ring"), labels=["a"], rate_hz=100.0, gate_chi=3.0)


def test_200_markers_on_8_cameras_are_all_tracked_under_their_own_ids() -> None:
    """Many markers (the bench's scaling case): dense images where gates overlap, every blob free at the start
    (the ray pairs pruned by the epipolar constraint, blobs found by sorted search); all 200 come out from the
    second frame set on, each near its marker and under the same ID all along."""
    rate = 120.0
    truth = moving_markers(200, 24, rate)
    rig = ring_rig(8)
    tracker = Tracker(rig, [f"M{i:03d}" for i in range(200)], mode="nview", rate_hz=rate)
    owner = []
    for f, blobs in enumerate(synthetic_blobs(rig, truth, rate)):
        p = tracker.step(blobs, f, round(f * 1e9 / rate)).p_mm
        if f == 0:
            continue  # a new identity needs `confirm_frames` = 2 frame sets in a row
        assert np.isfinite(p[:, 0]).all()
        dist = np.linalg.norm(p[:, None] - truth[f][None], axis=2)  # (ID, true marker)
        assert dist.min(axis=1).max() < 3.0
        owner.append(dist.argmin(axis=1))
    assert len(set(owner[0])) == 200  # one marker per ID ...
    assert (np.array(owner) == owner[0]).all()  # ... and no ID switch


@pytest.mark.slow
def test_sorted_search_fuses_a_take_exactly_as_the_all_pairs_search(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Few markers are gated by comparing every blob with every marker; many, by a sorted search (and the ray
    pairs of acquisition pruned by the epipolar constraint). Forced on a take of 25 markers with ghost blobs,
    the sorted paths give the very same tracks."""
    args = [
        "simulate",
        "--scene",
        "walk",
        "--rig",
        "paper",
        "--frames",
        "60",
        "--ghosts",
        "2",
        "--mode",
        "nview",
    ]
    assert main([*args, "--out", str(tmp_path / "all.mcap")]) == 0
    monkeypatch.setattr(fusion.nview.gating, "_DENSE_LIMIT", -1)
    monkeypatch.setattr(fusion.nview.candidates, "_PAIR_LIMIT", -1)
    assert main([*args, "--out", str(tmp_path / "sorted.mcap")]) == 0
    a = fused_arrays(tmp_path / "all.mcap", include_predicted=True)
    b = fused_arrays(tmp_path / "sorted.mcap", include_predicted=True)
    np.testing.assert_array_equal(a[0], b[0])  # frames
    np.testing.assert_array_equal(a[2], b[2])  # marker classes
    np.testing.assert_array_equal(a[1], b[1])  # positions, NaN where not output


@pytest.mark.parametrize("n_cameras", [4, 8, 16])
def test_epipolar_pruning_keeps_every_ray_intersection(
    monkeypatch: pytest.MonkeyPatch, n_cameras: int
) -> None:
    """Acquisition intersects the rays of free blobs in pairs of cameras; with many blobs it skips the pairs far
    from each other's epipolar plane first. Markers, ghost blobs and points on a baseline (rays along it): the
    same intersections, in the same order, as every pair."""
    rng = np.random.default_rng(n_cameras)
    rig = ring_rig(n_cameras)
    cams = CameraStack.of(rig.cameras)
    X = rng.uniform([-800.0, -800.0, 100.0], [800.0, 800.0, 1700.0], size=(150, 3))
    X = np.vstack(
        [
            X,
            cams.centers_mm[0]
            + np.linspace(0.2, 0.8, 4)[:, None] * (cams.centers_mm[1] - cams.centers_mm[0]),
        ]
    )
    uv, _, z = cams.project(X)
    cam_of, xn = [], []
    for c in range(n_cameras):
        pts = uv[c][z[c] > 0] + rng.normal(0.0, 0.3, size=(int((z[c] > 0).sum()), 2))
        pts = np.vstack([pts, rng.uniform([0.0, 0.0], [752.0, 480.0], size=(10, 2))])  # ghosts
        cam_of.append(np.full(len(pts), c))
        xn.append((pts - cams.c[c]) / cams.f[c])
    args = (cams, np.concatenate(cam_of), np.concatenate(xn), 8.0, np.sin(np.radians(3.0)), 50.0)
    monkeypatch.setattr(fusion.nview.candidates, "_PAIR_LIMIT", 10**12)
    every = pair_candidates(*args)
    monkeypatch.setattr(fusion.nview.candidates, "_PAIR_LIMIT", -1)
    pruned = pair_candidates(*args)
    assert len(every[0]) > 1000
    for a, b in zip(every, pruned, strict=True):
        np.testing.assert_array_equal(a, b)


def test_many_ray_pairs_keep_one_point_per_marker_and_drop_lone_crossings() -> None:
    """A marker seen by m cameras makes m(m-1)/2 pair points within the triangulation noise; a chance crossing of
    two rays is alone. Beyond `POINT_LIMIT` points acquisition keeps one point per small cell where >= 3 agree."""
    rng = np.random.default_rng(3)
    markers = rng.uniform(-800.0, 800.0, size=(20, 3))
    markers[1] = markers[0] + (27.0, 0.0, 0.0)  # two markers a marker's width apart stay two
    per_marker = [m + rng.normal(0.0, 0.3, size=(45, 3)) for m in markers]  # 10 cameras: 45 pairs
    two_view = markers[2] + rng.normal(0.0, 0.3, size=(1, 3))  # seen by two cameras: one pair point
    ghosts = rng.uniform(-900.0, 900.0, size=(300, 3))
    X = np.vstack([*per_marker, two_view, ghosts])
    gap = rng.uniform(0.0, 8.0, len(X))
    keep = multi_pair_points(X, gap, 4.0)
    assert np.all(np.diff(keep) > 0)  # in the input's order
    kept = X[keep]
    nearest = np.linalg.norm(kept[:, None] - markers[None], axis=2)
    assert np.all(nearest.min(axis=1) < 5.0)  # no ghost survives
    assert set(nearest.argmin(axis=1)) == set(range(20))  # every marker does
    assert len(keep) <= 20 * 8  # one point per cell: at most the 8 cells a marker's cloud can straddle
    for k in keep:  # each kept point is the smallest gap of its cell
        same = np.all(np.floor(X / 4.0) == np.floor(X[k] / 4.0), axis=1)
        assert gap[k] == gap[same].min()


def test_32_cameras_acquire_every_marker_from_a_cold_start_through_the_thinned_pairs(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """32 ring cameras, 25 walking markers, nothing tracked: the free blobs make ~5,000 ray-pair points (a cold
    start took 90 ms a frame set, and a cluster centre fell behind for good). Thinned, every marker is found
    within 4 frame sets, where the exhaustive acquisition puts it, under one ID each."""
    rig = ring_rig(32)
    scene = get_scene("walk", 0)
    rate_hz = scene.rate_hz
    frames = range(100, 106)
    truth = scene.positions_mm[100:106]
    blobs = synthetic_blobs(rig, truth, rate_hz)
    calls: list[int] = []
    original = multi_pair_points

    def counted(X: np.ndarray, gap: np.ndarray, cell_mm: float) -> np.ndarray:
        calls.append(len(X))
        return original(X, gap, cell_mm)

    monkeypatch.setattr(fusion.nview.births, "multi_pair_points", counted)
    runs = {}
    for limit in (fusion.nview.candidates.POINT_LIMIT, 10**12):
        monkeypatch.setattr(fusion.nview.births, "POINT_LIMIT", limit)
        tracker = Tracker(rig, [], mode="nview", rate_hz=rate_hz, marker_diameter_mm=25.0)
        runs[limit] = [tracker.step(b, b[0].frame_index, b[0].t_ns) for b in blobs]
    assert calls and calls[0] > fusion.nview.candidates.POINT_LIMIT  # the thinning ran on the cold start
    thinned, exhaustive = runs[fusion.nview.candidates.POINT_LIMIT], runs[10**12]
    for k in range(3, len(frames)):
        a, b = thinned[k], exhaustive[k]
        assert len(a.ids) == len(b.ids) == 25
        d = np.linalg.norm(a.p_mm[:, None] - truth[k][None], axis=2)
        assert len(set(d.argmin(axis=1).tolist())) == 25 and d.min(axis=1).max() < 2.0  # one ID per marker
        near = np.linalg.norm(a.p_mm[:, None] - b.p_mm[None], axis=2).min(axis=1)
        assert near.max() < 2.0


def test_with_a_prior_the_view_dropped_is_the_one_whose_removal_fits_best() -> None:
    # Three views, camera 5's blob a neighbour's 8 px off: the fit of all three is pulled so that camera 0
    # reprojects worst. Dropping it (no prior) leaves cameras 1 + 5, which agree (two views always nearly do)
    # 50 mm off in depth; with a prior, leave-one-out drops camera 5 (dense_ring, frame 12: a newborn thrown
    # onto its neighbour; the tracker's `refit_far`).
    rig = make_preset("ring")
    cams = CameraStack.of(rig.cameras)
    X = np.array([[100.0, -50.0, 900.0]])
    uv, _, _ = cams.project(X)
    uv = uv.transpose(1, 0, 2).copy()  # (1, C, 2)
    uv[0, 5] += (0.0, 8.0)
    used = np.zeros((1, len(rig.cameras)), dtype=bool)
    used[0, [0, 1, 5]] = True
    w = np.ones(used.shape)
    thr = np.full(used.shape, 3.0)
    worst = triangulate_views(cams, uv, used, w, thr, min_keep=2)
    assert worst.used[0].tolist() == [i in (1, 5) for i in range(len(rig.cameras))]
    assert np.linalg.norm(worst.X[0] - X[0]) > 20.0
    vague = (X + 30.0, np.eye(3)[None] / 1000.0**2)  # a prediction 52 mm off, σ 1 m: the fit decides
    res = triangulate_views(cams, uv, used, w, thr, min_keep=2, prior=vague)
    assert res.used[0].tolist() == [i in (0, 1) for i in range(len(rig.cameras))]
    np.testing.assert_allclose(res.X[0], X[0], atol=1e-6)
    # A prediction (the prior: position, inverse covariance) where cameras 1 + 5 meet picks that fit instead:
    # of two fits nearly as good, the one nearer the prediction.
    pair = triangulate_views(cams, uv, used & (np.arange(used.shape[1]) != 0), w, thr, min_keep=2)
    prior = (pair.X.copy(), np.eye(3)[None] / 2.0**2)
    near = triangulate_views(cams, uv, used, w, thr, min_keep=2, prior=prior)
    assert near.used[0].tolist() == [i in (1, 5) for i in range(len(rig.cameras))]
    assert np.linalg.norm(near.X[0] - X[0]) > 20.0


def test_a_newborn_next_to_a_touching_neighbour_keeps_its_id(tmp_path: Path) -> None:
    # dense: truth markers 18 and 43 are 29 mm apart (their blobs touch); 43 is tracked from frame 1, 18 is
    # born at frame 11 from two halves of a split blob. At frame 12 its three views are those halves' one and
    # a neighbour's blob: dropping the view reprojecting worst threw it 65 mm off and the two tracks exchanged
    # at frame 14; `refit_far` (on by default) drops the neighbour's blob instead.
    rec, out = tmp_path / "dense.mcap", tmp_path / "dense_nview.mcap"
    assert main(["simulate", "--scene", "dense", "--rig", "ring", "--frames", "21", "--out", str(rec)]) == 0
    assert main(["process", "--detections", str(rec), "--out", str(out)]) == 0
    truth = get_scene("dense").positions_mm
    frames, points, _cls, _labels, _ = fused_arrays(out, include_predicted=True)
    row = {int(f): k for k, f in enumerate(frames)}

    def nearest(frame: int, marker: int) -> tuple[int, float]:
        d = np.linalg.norm(points[row[frame]] - truth[frame, marker], axis=1)
        return int(np.nanargmin(d)), float(np.nanmin(d))

    for marker in (18, 43):
        track, _ = nearest(11, marker)
        for frame in (12, 14, 20):
            now, dist = nearest(frame, marker)
            assert now == track and dist < 10.0, (marker, frame, dist)


@pytest.mark.parametrize("nearer", [True, False])
def test_a_reacquired_ankle_keeps_to_its_own_pair_when_the_heel_falls_in_its_gate(
    tmp_path: Path, nearer: bool
) -> None:
    """Issue 12: paper_scene at 30 fps, frame 30: the left ankle, hidden for 4 frames, is taken back from 2
    cameras with its velocity unknown, so at frame 31 its gate is ~50 mm wide. Cameras 6 and 7 see the ankle 36
    mm from its prediction, cameras 0 and 1 the heel 93 mm off; outlier rejection kept the heel's pair (the
    two-two split is decided by which view reprojects worst) and the ankle's ID moved onto the heel. The views
    it dropped, fitted on their own, lie nearer the prediction: that fix is kept (`refit_nearer`)."""
    out = tmp_path / "paper.mcap"
    args = ["simulate", "--scene", "paper", "--rig", "paper", "--frames", "40", "--mode", "nview"]
    assert main([*args, "--option", f"refit_nearer={str(nearer).lower()}", "--out", str(out)]) == 0
    scene = get_scene("paper")
    frames, points, _cls, _, _ = fused_arrays(out, include_predicted=True)
    row = {int(f): k for k, f in enumerate(frames)}
    ank, hee = scene.labels.index("LANK"), scene.labels.index("LHEE")

    def dist(frame: int, column: int, marker: int) -> float:
        return float(np.linalg.norm(points[row[frame], column] - scene.positions_mm[frame, marker]))

    d30 = np.linalg.norm(points[row[30]] - scene.positions_mm[30, ank], axis=1)
    column = int(np.nanargmin(d30))  # the ankle's ID as it is taken back
    assert d30[column] < 5.0
    on_ankle = [dist(f, column, ank) < 5.0 for f in range(31, 37)]
    if nearer:
        assert all(on_ankle), on_ankle
    else:  # the old choice, kept as the option's off state: the ID jumps to the heel
        assert dist(31, column, hee) < 5.0


def test_paper_scene_feet_keep_their_ids_through_the_second_stride(tmp_path: Path) -> None:
    """Issue 12: paper_scene's feet, seen by two cameras at a time at 30 fps, are lost and found every stride.
    From the second stride on each foot marker keeps one ID: a lost marker that never learnt rigid partners
    (its brief visits) pays for the missing evidence when a birth takes a lost ID too, so a returning heel goes
    back to its own slot (one partner agrees) rather than to the partnerless ankle's (frames 240, 272, 278
    swapped before)."""
    out = tmp_path / "paper.mcap"
    args = ["simulate", "--scene", "paper", "--rig", "paper", "--frames", "300", "--mode", "nview"]
    assert main([*args, "--out", str(out)]) == 0
    scene = get_scene("paper")
    frames, points, _cls, _, _ = fused_arrays(out, include_predicted=True)
    later = frames >= 111  # the first stride's births and swaps are over
    for name in ("LANK", "RANK", "LHEE", "RHEE", "RTOE"):
        j = scene.labels.index(name)
        dist = np.linalg.norm(points[later] - scene.positions_mm[frames[later], j][:, None], axis=2)
        dist = np.where(np.isfinite(dist), dist, np.inf)  # (F, IDs): the output columns are the IDs
        on = dist.min(axis=1) < 10.0
        ids = set(dist.argmin(axis=1)[on].tolist())
        assert on.sum() >= 5, name  # the marker is tracked in this stretch (the right ankle only briefly)
        assert len(ids) == 1, f"{name} changed ID: output columns {sorted(ids)}"


def test_finger_and_wrist_sharing_blobs_in_most_views_keep_their_ids(tmp_path: Path) -> None:
    """Issue 12 item 1: on 85_02 the right hand's RFIN and RWRB, ~50 mm apart, project within a few pixels of
    each other in most ring cameras from frame ~600 (one blob, flagged merged in some views, a round unflagged
    one in others). The blob one marker took at full weight, its centroid between the two, carried the other
    off: the two IDs exchanged at 619 and back at 636–643 (they still do with `--option double_share=0`). Now
    the taker's view of a blob both predictions fall in weighs as a merged one, the fix leans on the cameras
    that see them apart, and each marker keeps its ID."""
    c3d = DATA / "c3d" / "85_02.c3d"
    spec = f"c3d:{c3d}"
    out = tmp_path / "hand.mcap"
    args = ["simulate", "--scene", spec, "--rig", "ring", "--start", "240", "--frames", "410"]
    assert main([*args, "--out", str(out)]) == 0
    scene = get_scene(spec)
    fin, wrb = scene.labels.index("Male:RFIN"), scene.labels.index("Male:RWRB")
    rig = RecordingReader(out).rig()
    assert rig is not None
    # The situation: in most of the 8 cameras the two markers are within a blob's width of each other.
    p = scene.positions_mm[606, [fin, wrb]]
    apart = [float(np.linalg.norm(np.subtract(*cam.project(p)))) for cam in rig.cameras]
    assert sum(d < 6.0 for d in apart) >= 5, apart
    frames, points, _cls, _, _ = fused_arrays(out, include_predicted=True)
    near = (frames >= 598) & (frames <= 646)
    owners = []
    for j in (fin, wrb):
        dist = np.linalg.norm(points[near] - scene.positions_mm[frames[near], j][:, None], axis=2)
        dist = np.where(np.isfinite(dist), dist, np.inf)  # (F, IDs)
        best = dist.min(axis=1)  # tracked all along; RFIN strays up to ~34 mm while seen in merged views only
        assert best.max() < 40.0 and np.median(best) < 10.0, (scene.labels[j], best.max(), np.median(best))
        ids = dist.argmin(axis=1)
        assert len(set(ids.tolist())) == 1, f"{scene.labels[j]} changed ID: output columns {sorted(set(ids))}"
        owners.append(int(ids[0]))
    assert owners[0] != owners[1]


@pytest.mark.parametrize("partner_velocity", [True, False])
def test_a_marker_taken_back_after_an_occlusion_moves_with_its_segment_at_once(
    partner_velocity: bool,
) -> None:
    """A 4-marker segment crossing the volume at 1 m/s, one marker hidden for 30 frame sets (a quarter second:
    lost, carried by its rigid partners): it comes back under its own ID, and from its first frame back its
    velocity is its partners' (the output's `v_mm_s`), not 0 as for a marker seen for the first time (the next
    prediction would trail it by 8 mm a frame set at 120 Hz)."""
    rate = 120.0
    offsets = np.array([[0.0, 0.0, 0.0], [120.0, 0.0, 0.0], [0.0, 90.0, 0.0], [40.0, 40.0, 70.0]])
    t = np.arange(130) / rate
    centre = np.stack([-500.0 + 1000.0 * t, np.zeros_like(t), np.full_like(t, 1000.0)], axis=1)
    truth = centre[:, None, :] + offsets[None]  # (F, 4, 3)
    truth[60:90, 0] = np.nan  # marker 0 hidden
    rig = ring_rig(8)
    tracker = Tracker(
        rig, [], mode="nview", rate_hz=rate, config={"reacquire_partner_velocity": partner_velocity}
    )
    frames = [
        tracker.step(b, f, round(f * 1e9 / rate)) for f, b in enumerate(synthetic_blobs(rig, truth, rate))
    ]

    def row_of_marker0(f: int) -> int:
        d = np.linalg.norm(frames[f].p_mm - truth[f, 0], axis=1)
        assert d.min() < 3.0, f"frame {f}: marker 0 not fused"
        return int(np.argmin(d))

    before = int(frames[59].ids[row_of_marker0(59)])
    back = row_of_marker0(90)
    assert int(frames[90].ids[back]) == before  # its own ID
    vx = float(frames[90].v_mm_s[back, 0])
    if partner_velocity:
        assert abs(vx - 1000.0) < 100.0, vx
    else:
        assert abs(vx) < 1.0, vx  # the old start: at rest


def test_a_marker_one_camera_sees_is_predicted_along_that_cameras_ray(tmp_path: Path) -> None:
    """Issue 12: the paper scene's feet at 30 fps are often seen by one camera only, for a few frames. Each such
    marker is output as a prediction; corrected by its one blob (`one_view_chi2`, an extended Kalman update on
    the pixel) the prediction stays on that blob's ray: its median error against the truth is less than half of
    the plain prediction's, and no identity changes for it."""
    scene = get_scene("paper")

    def predicted_errors(option: str) -> tuple[np.ndarray, float]:
        out = tmp_path / f"paper_{option.replace('=', '_')}.mcap"
        args = ["simulate", "--scene", "paper", "--rig", "paper", "--frames", "120", "--mode", "nview"]
        assert main([*args, "--option", option, "--out", str(out)]) == 0
        frames, points, cls, _, _ = fused_arrays(out, include_predicted=True)
        errors = [
            float(np.nanmin(np.linalg.norm(scene.positions_mm[f] - points[k, j], axis=1)))
            for k, f in enumerate(frames)
            for j in np.flatnonzero(cls[k] == MarkerClass.PREDICTED)
        ]
        return np.asarray(errors), _score(tmp_path, out, "scene:paper")["id_switches"]

    plain, plain_switches = predicted_errors("one_view_chi2=0")
    on_ray, switches = predicted_errors("one_view_chi2=9")
    assert plain.size > 40 and on_ray.size > 40  # the same moments: markers coasting with one camera's blob
    assert np.median(on_ray) < 0.5 * np.median(plain), (np.median(on_ray), np.median(plain))
    assert switches <= plain_switches
