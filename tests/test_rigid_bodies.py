"""Rigid bodies (issue 14): definition, tracking on the mock scenes' truth (with fusion-like noise, clutter, the
scenes' occlusions and ghosts), two similar bodies that must not swap, and every way out: REST, the WebSocket,
MCAP, the CSV export, `mvcap simulate` / `evaluate` / `rigidbody define` on real mock cameras."""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from appliance.compose import build_appliance
from appliance.config import parse_config
from appliance.offline import scene_body_definitions
from appliance.recording import RecordingReader, RecordingWriter, record_frame_set
from appliance.rigid_service import load_definitions
from fusion.rigid import (
    RigidBodyDefinition,
    RigidBodyTracker,
    define_body,
    matrix_from_quat,
    quat_from_matrix,
    rotvec_exp,
    rotvec_log,
    similar_bodies,
)
from mvcap.errors import ConfigError
from mvcap.geometry import Rig
from mvcap.messages import BodyStatus, FusedFrame, MarkerClass, RigidBodyPose
from mvcap.presets import make_preset
from mvcap.world import Scene, get_scene
from mvcap.world.bodies import DRONE_MM, TWIN_SCALE, BodyTruth, scene_bodies
from tests.cli import run_mvcap
from tests.waiting import wait_until
from web.app import create_app

FloatArray = NDArray[np.float64]
NOISE_MM = 0.15  # per axis: about what nview's fused markers show on the mock


def run_cli(*args: str) -> str:
    done = run_mvcap(*args)
    assert done.returncode == 0, done.stderr
    return done.stdout


def _fused(frame: int, points: FloatArray, ids: NDArray[np.int64] | None = None) -> FusedFrame:
    n = points.shape[0]
    z = np.zeros((n, 3))
    cls = np.full(n, MarkerClass.SUBSYSTEM, dtype=np.int8)
    ids = np.arange(n, dtype=np.int64) if ids is None else ids
    return FusedFrame(frame, ids, (), points, z, z, z, cls, np.ones(n, dtype=np.int16))


def _measured(scene: Scene, frame: int, rng: np.random.Generator, clutter: FloatArray) -> FusedFrame:
    """The scene's present markers with noise, plus static clutter (another subject's markers), as fused."""
    p = scene.positions_mm[frame]
    p = p[np.isfinite(p).all(axis=1)]
    pts = np.concatenate([p + rng.normal(0.0, NOISE_MM, p.shape), clutter])
    return _fused(frame, pts, rng.permutation(pts.shape[0]).astype(np.int64))  # IDs mean nothing here


def _truth_pose(
    definition: RigidBodyDefinition, truth: BodyTruth, frame: int
) -> tuple[FloatArray, FloatArray]:
    """The truth pose of the definition's frame (the scene's body frame moved by the fixed offset)."""
    from mvcap.geometry import kabsch

    rx, tx, _ = kabsch(definition.markers_mm, truth.markers_body_mm)
    rt = Rotation.from_quat(truth.quat_xyzw[frame]).as_matrix()
    return rt @ rx, rt @ tx + truth.position_mm[frame]


def _track(scene: Scene, frames: range, seed: int = 0) -> dict[str, list[tuple[int, RigidBodyPose, int]]]:
    """Track the scene's bodies frame by frame: per body (frame, pose, how many of its markers were present)."""
    rng = np.random.default_rng(seed)
    clutter = rng.uniform([-1200, -1200, 0], [1200, 1200, 1800], (25, 3))
    defs = scene_body_definitions(scene)
    tracker = RigidBodyTracker(defs, scene.rate_hz)
    out: dict[str, list[tuple[int, RigidBodyPose, int]]] = {d.name: [] for d in defs}
    truths = scene_bodies(scene)
    for f in frames:
        poses = tracker.step(_measured(scene, f, rng, clutter), round(f / scene.rate_hz * 1e9))
        for pose, truth in zip(poses, truths, strict=True):
            present = int(np.isfinite(scene.positions_mm[f, list(truth.marker_indices)]).all(axis=1).sum())
            out[pose.name].append((f, pose, present))
    return out


def _errors(
    scene: Scene, name: str, rows: list[tuple[int, RigidBodyPose, int]]
) -> tuple[float, float, float]:
    """Position RMS (mm), rotation RMS (deg) over measured frames; availability when ≥ 3 markers present."""
    definition = next(d for d in scene_body_definitions(scene) if d.name == name)
    truth = next(b for b in scene_bodies(scene) if b.name == name)
    pos, rot, seen3, avail = [], [], 0, 0
    for f, pose, present in rows:
        seen3 += present >= 3
        avail += present >= 3 and pose.measured
        if pose.measured:
            r_t, p_t = _truth_pose(definition, truth, f)
            pos.append(float(np.linalg.norm(pose.p_mm - p_t)))
            rot.append(math.degrees(float(np.linalg.norm(rotvec_log(matrix_from_quat(pose.q_xyzw) @ r_t.T)))))
    return float(np.sqrt(np.mean(np.square(pos)))), float(np.sqrt(np.mean(np.square(rot)))), avail / seen3


def test_the_body_frame_is_the_documented_one_and_a_pose_round_trips() -> None:
    rot = Rotation.from_euler("zyx", [40, -20, 10], degrees=True).as_matrix()
    world = DRONE_MM @ rot.T + np.array([100.0, -50.0, 1200.0])
    body = define_body("drone", world, ["a", "b", "c", "d"])
    m = body.markers_mm
    assert np.allclose(m.mean(axis=0), 0.0, atol=1e-9)  # origin at the centroid
    assert abs(m[0, 1]) < 1e-9 and m[0, 0] > 0  # x points to marker 0 (in the plane normal to z)
    assert np.allclose(m[:3, 2], m[0, 2])  # z normal to the first three markers
    on_marker = define_body("drone", world, origin_marker=2)
    assert np.allclose(on_marker.markers_mm[2], 0.0) and on_marker.origin == "marker:2"
    with pytest.raises(ConfigError, match="in a line"):
        define_body("line", np.array([[0.0, 0, 0], [100, 0, 0], [200, 0.1, 0], [0, 50, 50]]))
    for q in Rotation.random(20, random_state=1).as_quat():
        r = matrix_from_quat(q)
        assert np.allclose(matrix_from_quat(quat_from_matrix(r)), r, atol=1e-12)
        assert np.allclose(rotvec_exp(rotvec_log(r)), r, atol=1e-9)
    assert RigidBodyDefinition.from_dict(body.to_dict()).marker_labels == ("a", "b", "c", "d")


def test_definition_warns_when_two_bodies_are_too_alike_but_not_for_the_twins() -> None:
    a = RigidBodyDefinition("a", DRONE_MM)
    nearly = RigidBodyDefinition(
        "nearly", DRONE_MM + np.array([[0.0, 0, 0], [1.5, 0, 0], [0, 0, 0], [0, 0, 0]])
    )
    twin_b = RigidBodyDefinition("twin_b", DRONE_MM * TWIN_SCALE)
    warnings = similar_bodies([a, nearly])
    assert len(warnings) == 1 and "'a' and 'nearly' are too alike" in warnings[0]
    assert similar_bodies([a, twin_b]) == []
    square = RigidBodyDefinition("square", np.array([[0.0, 0, 0], [100, 0, 0], [100, 100, 0], [0, 100, 0]]))
    assert "symmetric layout" in similar_bodies([square])[0]


@pytest.mark.parametrize("scene_name", ["drone", "walk+prop"])
def test_pose_is_accurate_and_available_whenever_three_markers_are_seen(scene_name: str) -> None:
    """Issue 14 targets: position RMS ≤ 0.3 mm, rotation RMS ≤ 0.2°, a pose whenever ≥ 3 markers are seen;
    the drone take holds a full occlusion, a return on 3 markers, a missing marker and a ghost next to it."""
    scene = get_scene(scene_name)
    frames = range(0, 1700) if scene_name == "drone" else range(0, 600)
    rows = _track(scene, frames)
    name = scene_bodies(scene)[0].name
    pos_rms, rot_rms, available = _errors(scene, name, rows[name])
    assert pos_rms <= 0.3 and rot_rms <= 0.2, (pos_rms, rot_rms)
    assert available == 1.0
    if scene_name == "drone":
        by_frame = {f: (pose, present) for f, pose, present in rows[name]}
        assert by_frame[630][0].status != BodyStatus.MEASURED  # fully occluded
        assert by_frame[661][0].measured and by_frame[661][0].body_markers.size == 3  # found again from 3
        ghosted = by_frame[1400][0]  # marker 1 missing, the ghost 35 mm from its place
        assert ghosted.measured and 1 not in ghosted.body_markers.tolist()


def test_two_similar_bodies_crossing_after_an_occlusion_never_swap() -> None:
    scene = get_scene("twins")
    rows = _track(scene, range(900, 1300), seed=2)
    defs = {d.name: d for d in scene_body_definitions(scene)}
    truths = {b.name: b for b in scene_bodies(scene)}
    for name, body_rows in rows.items():
        for f, pose, present in body_rows:
            if pose.measured:
                _, p_t = _truth_pose(defs[name], truths[name], f)
                assert np.linalg.norm(pose.p_mm - p_t) < 1.0, (name, f)  # its own body, never the other
            elif present >= 3:
                raise AssertionError(f"{name}: no pose at frame {f} with {present} markers seen")
    assert sum(p.measured for _, p, _ in rows["twin_a"]) > 350


def test_a_ghost_inside_the_gate_is_cut_out_by_the_body_distances() -> None:
    body = define_body("drone", DRONE_MM)
    tracker = RigidBodyTracker([body], 120.0)
    rng = np.random.default_rng(5)
    for f in range(40):
        rot = Rotation.from_rotvec([0.0, 0.0, 0.01 * f]).as_matrix()
        pts = body.markers_mm @ rot.T + np.array([2.0 * f, 0.0, 1000.0]) + rng.normal(0, 0.1, (4, 3))
        if f >= 20:  # marker 1 gone, a ghost 6 mm from where it was
            pts = np.concatenate([pts[[0, 2, 3]], pts[1:2] + np.array([6.0, 0.0, 0.0])])
        pose = tracker.step(_fused(f, pts), round(f / 120 * 1e9))[0]
        assert pose.measured and pose.rms_mm < 0.5
    assert sorted(pose.body_markers.tolist()) == [0, 2, 3]


def test_defining_another_body_keeps_the_tracked_ones_moving_on() -> None:
    """A body defined (or redefined) while others are tracked: the others keep their filter (their velocity,
    no restart from rest), whatever their new order; a body whose geometry changed starts again."""
    drone = define_body("drone", DRONE_MM)
    prop = define_body("prop", DRONE_MM * 1.6)
    tracker = RigidBodyTracker([drone, prop], 120.0)

    def markers(f: int) -> FloatArray:
        rot = Rotation.from_rotvec([0.0, 0.0, 0.01 * f]).as_matrix()
        at = [np.array([2.0 * f, 0.0, 1000.0]), np.array([-800.0, 1.0 * f, 1200.0])]
        return np.concatenate([b.markers_mm @ rot.T + p for b, p in zip((drone, prop), at, strict=True)])

    for f in range(30):
        tracker.step(_fused(f, markers(f)), round(f / 120 * 1e9))
    bigger = define_body("drone", DRONE_MM * 1.2)  # redefined: another geometry
    tracker.set_bodies([prop, bigger])
    prop_pose, drone_pose = tracker.step(_fused(30, markers(30)), round(30 / 120 * 1e9))
    assert prop_pose.name == "prop" and prop_pose.measured
    np.testing.assert_allclose(prop_pose.v_mm_s, [0.0, 120.0, 0.0], atol=1.0)  # 1 mm a frame, still known
    assert (
        drone_pose.name == "drone"
    )  # its old track forgotten, and its old markers do not fit its new geometry
    assert drone_pose.status == BodyStatus.LOST


def test_poses_go_to_mcap_one_channel_per_body_and_to_csv(tmp_path: Path) -> None:
    rig: Rig = make_preset("paper")
    body = define_body("wand", DRONE_MM)
    tracker = RigidBodyTracker([body], 100.0)
    path = tmp_path / "bodies.mcap"
    with RecordingWriter(path, rig, [], 25.0, {"rate_hz": 100.0, "rigid_bodies": [body.to_dict()]}) as w:
        for f in range(5):
            fused = _fused(f, body.markers_mm + np.array([10.0 * f, 0.0, 1000.0]))
            record_frame_set(w, f * 10_000_000, fused, [], [], {}, tracker.step(fused, f * 10_000_000))
    reader = RecordingReader(path)
    assert reader.channel_counts()["/rigid_body/wand"] == 5
    poses = list(reader.bodies())
    assert [p.frame_index for p in poses] == list(range(5)) and all(p.measured for p in poses)
    assert np.allclose(poses[3].p_mm, [30.0, 0.0, 1000.0], atol=1e-6)
    assert np.allclose(poses[3].q_xyzw, [0.0, 0.0, 0.0, 1.0], atol=1e-9)
    out = tmp_path / "bodies.csv"
    run_cli("export", str(path), "--format", "csv", "--bodies", "--out", str(out))
    rows = list(csv.DictReader(out.open()))
    assert len(rows) == 5 and rows[3]["wand_x_mm"] == "30.000" and rows[3]["wand_status"] == "measured"
    assert rows[3]["wand_qw"] == "1.000000" and rows[3]["wand_markers"] == "4"


def _config(tmp_path: Path, **extra: Any) -> Any:
    data: dict[str, Any] = {
        "rig": "paper",
        "scene": "drone",
        "cameras": [{"url": f"mock://paper/{i}"} for i in range(4)],
        "capture": {"fps_hz": 30.0, "workers": "threads"},
        "recording": {"folder": str(tmp_path / "takes"), "min_free_mb": 1.0},
        **extra,
    }
    return parse_config(data, "test")


def _measured_markers(c: TestClient) -> list[Any]:
    """The latest measured markers when there are 4 or more (the drone in view), else []."""
    r = c.get("/api/v1/markers/latest")
    if r.status_code != 200:
        return []
    ms = [m for m in r.json()["markers"] if m["class"] != 3]
    return ms if len(ms) >= 4 else []


@pytest.mark.slow
def test_rest_defines_a_body_from_a_sphere_and_the_live_feed_carries_its_pose(tmp_path: Path) -> None:
    app = create_app(build_appliance(_config(tmp_path)))
    with TestClient(app, base_url="http://127.0.0.1") as c:
        assert c.get("/api/v1/rigid-bodies").json()["definitions"] == []
        seen: list[frozenset[int]] = []

        def settled() -> list[Any]:  # as an operator would: the prop in view, its markers steady, then define
            ms = _measured_markers(c)
            seen.append(frozenset(m["id"] for m in ms))
            return ms if len(seen) >= 10 and len(set(seen[-10:])) == 1 and seen[-1] else []

        ms = wait_until(settled, 30.0, "four drone markers measured steadily for 10 polls")
        centre = np.mean([m["p"] for m in ms], axis=0).tolist()
        r = c.post("/api/v1/rigid-bodies", json={"name": "drone", "centre_mm": centre, "radius_mm": 250.0})
        assert r.status_code == 201, r.text
        assert len(r.json()["definition"]["markers_mm"]) >= 4
        again = c.post(
            "/api/v1/rigid-bodies", json={"name": "drone", "centre_mm": centre, "radius_mm": 250.0}
        )
        assert again.status_code == 409
        empty = c.post(
            "/api/v1/rigid-bodies", json={"name": "x", "centre_mm": [5e3, 5e3, 5e3], "radius_mm": 1}
        )
        assert empty.status_code == 409 and "needs 3 or more" in empty.json()["detail"]

        def measured() -> dict[str, Any]:
            poses = c.get("/api/v1/rigid-bodies").json()["poses"]
            return dict(poses[0]) if poses and poses[0]["status"] == "measured" else {}

        pose = wait_until(measured, 30.0, "a measured drone pose")
        assert pose["rms_mm"] < 2.0 and abs(np.linalg.norm(pose["q_xyzw"]) - 1.0) < 1e-5
        with c.websocket_connect("ws://127.0.0.1/api/v1/live") as ws:
            msg = json.loads(ws.receive_text())
            assert [b["name"] for b in msg["bodies"]] == ["drone"]
    stored = load_definitions(tmp_path / "state" / "rigid-bodies.json")
    assert [b.name for b in stored] == ["drone"]
    with TestClient(create_app(build_appliance(_config(tmp_path))), base_url="http://127.0.0.1") as c:
        defs = c.get("/api/v1/rigid-bodies").json()["definitions"]  # kept over a restart
        assert [(d["name"], d["source"]) for d in defs] == [("drone", "defined")]


def test_config_bodies_are_checked_and_listed(tmp_path: Path) -> None:
    body = {"name": "wand", "markers_mm": DRONE_MM.tolist()}
    app = create_app(build_appliance(_config(tmp_path, rigid_bodies=[body], capture={"autostart": False,
                                                                                    "workers": "threads"})))  # fmt: skip
    with TestClient(app, base_url="http://127.0.0.1") as c:
        out = c.get("/api/v1/rigid-bodies").json()
        assert out["frame"] is None and out["poses"] == []
        assert out["definitions"][0]["source"] == "config" and len(out["definitions"][0]["markers_mm"]) == 4
    with pytest.raises(ConfigError, match="rigid_bodies"):
        _config(tmp_path, rigid_bodies=[{"name": "bad name", "markers_mm": DRONE_MM.tolist()}])
    with pytest.raises(ConfigError, match="rigid_bodies"):
        _config(tmp_path, rigid_bodies=[{"name": "two", "markers_mm": DRONE_MM[:2].tolist()}])


@pytest.mark.slow
def test_simulate_evaluate_and_define_from_a_take_on_mock_cameras(tmp_path: Path) -> None:
    take = tmp_path / "drone.mcap"
    run_cli("simulate", "--scene", "drone", "--frames", "90", "--start", "640", "--out", str(take))
    report = tmp_path / "score.json"
    run_cli("evaluate", str(take), "--truth", "scene:drone", "--json", str(report))
    score = json.loads(report.read_text())["rigid_bodies"][0]
    assert score["name"] == "drone" and score["swaps"] == 0 and score["availability"] == 1.0
    assert score["position_rms_mm"] <= 0.3 and score["rotation_rms_deg"] <= 0.2
    last = next(f for f in RecordingReader(take).fused() if f.frame_index == 720)
    ids = [int(i) for i, c in zip(last.ids, last.marker_class, strict=True) if c != MarkerClass.PREDICTED][:3]
    bodies = tmp_path / "bodies.json"
    run_cli("rigidbody", "define", "--take", str(take), "--frame", "720", "--markers",
            ",".join(map(str, ids)), "--name", "part", "--out", str(bodies))  # fmt: skip
    assert [b.n_markers for b in load_definitions(bodies)] == [3]


def test_a_marker_its_cameras_disagree_on_barely_moves_the_pose() -> None:
    """One drone marker 2 mm off (its blobs merged with a neighbour's in some views) with a reprojection residual
    ten times the others': weighted by its residual, the pose stays within 0.1° and 0.3 mm of the truth, where
    the unweighted fit of the same markers is off by several times that."""
    from fusion.rigid import RigidBodyTracker, define_body

    body = define_body("drone", DRONE_MM)
    r_true = Rotation.from_euler("xyz", [10.0, -20.0, 35.0], degrees=True).as_matrix()
    t_true = np.array([100.0, -50.0, 1100.0])
    world = body.markers_mm @ r_true.T + t_true
    world[3] += np.array([2.0, 0.0, 0.0])
    z = np.zeros((4, 3))
    cls = np.full(4, MarkerClass.SUBSYSTEM, dtype=np.int8)

    def pose_error(residual_px: NDArray[np.float64]) -> tuple[float, float]:
        tracker = RigidBodyTracker([body], 120.0)
        f = FusedFrame(0, np.arange(4), ("", "", "", ""), world, z, z, z, cls, np.full(4, 8, dtype=np.int16),
                       residual_px=residual_px, camera_mask=np.full(4, 0xFF))  # fmt: skip
        [pose] = tracker.step(f, 1)
        assert pose.status == BodyStatus.MEASURED and len(pose.marker_ids) == 4
        rot = Rotation.from_quat(pose.q_xyzw).as_matrix() @ r_true.T
        return float(np.degrees(np.linalg.norm(Rotation.from_matrix(rot).as_rotvec()))), float(
            np.linalg.norm(pose.p_mm - t_true)
        )

    rot_w, pos_w = pose_error(np.array([0.03, 0.03, 0.03, 0.4]))
    rot_u, pos_u = pose_error(np.full(4, 0.03))  # the same residual everywhere: the plain fit
    assert rot_w < 0.1 and pos_w < 0.3
    assert rot_u > 3 * rot_w and pos_u > 2 * pos_w


def test_a_marker_only_two_cameras_saw_barely_moves_the_pose_even_with_no_residual() -> None:
    """One drone marker 1.5 mm off along a line its two cameras cannot see (their residual is 0.02 px, the others'
    0.03 px): weighted as a 2-view marker, the pose stays within 0.1° and 0.3 mm of the truth; the same point
    reported by all 8 cameras (so its tiny residual is believed) pulls the pose several times further."""
    from fusion.rigid import RigidBodyTracker, define_body

    body = define_body("drone", DRONE_MM)
    r_true = Rotation.from_euler("xyz", [-15.0, 25.0, 70.0], degrees=True).as_matrix()
    t_true = np.array([-200.0, 300.0, 900.0])
    world = body.markers_mm @ r_true.T + t_true
    world[2] += np.array([0.0, 1.5, 0.0])
    z = np.zeros((4, 3))
    cls = np.full(4, MarkerClass.SUBSYSTEM, dtype=np.int8)
    residual_px = np.array([0.03, 0.03, 0.02, 0.03])

    def pose_error(mask_of_marker_2: int) -> tuple[float, float]:
        tracker = RigidBodyTracker([body], 120.0)
        mask = np.array([0xFF, 0xFF, mask_of_marker_2, 0xFF])
        f = FusedFrame(0, np.arange(4), ("", "", "", ""), world, z, z, z, cls, np.full(4, 8, dtype=np.int16),
                       residual_px=residual_px, camera_mask=mask)  # fmt: skip
        [pose] = tracker.step(f, 1)
        assert pose.status == BodyStatus.MEASURED and len(pose.marker_ids) == 4
        rot = Rotation.from_quat(pose.q_xyzw).as_matrix() @ r_true.T
        return float(np.degrees(np.linalg.norm(Rotation.from_matrix(rot).as_rotvec()))), float(
            np.linalg.norm(pose.p_mm - t_true)
        )

    rot_2, pos_2 = pose_error(0b101)  # cameras 0 and 2
    rot_8, pos_8 = pose_error(0xFF)
    assert rot_2 < 0.1 and pos_2 < 0.3, (rot_2, pos_2)
    assert rot_8 > 3 * rot_2 and pos_8 > 2 * pos_2, (rot_8, rot_2, pos_8, pos_2)


def test_with_a_marker_missing_the_rotation_leans_on_the_filter_and_a_turn_still_is_not_lagged() -> None:
    """The drone flown on 3 of its 4 markers (marker 1 hidden throughout): the rotation of a 3-marker fit is
    noisier, so the filter's rotation gain for it is lower (`_rotation_gain`); the rotation RMS then stays under
    the 0.2° target where the raw fits (`alpha_rotation=1`) do not, and with every marker seen the reported
    rotation follows the figure-eight's turns as closely as the raw fits do."""
    from fusion.rigid import RigidTrackerOptions

    scene = get_scene("drone")
    truth = scene_bodies(scene)[0]
    definition = scene_body_definitions(scene)[0]
    cols = list(truth.marker_indices)

    def rot_rms(alpha_rotation: float, hide: int | None) -> float:
        rng = np.random.default_rng(3)
        tracker = RigidBodyTracker(
            [definition], scene.rate_hz, RigidTrackerOptions(alpha_rotation=alpha_rotation)
        )
        err = []
        for f in range(0, 600):
            p = scene.positions_mm[f, cols]
            keep = [k for k in range(len(cols)) if k != hide and np.isfinite(p[k]).all()]
            pts = p[keep] + rng.normal(0.0, 0.3, (len(keep), 3))
            pose = tracker.step(_fused(f, pts), round(f / scene.rate_hz * 1e9))[0]
            if pose.measured and f > 10:
                r_t, _ = _truth_pose(definition, truth, f)
                err.append(
                    math.degrees(float(np.linalg.norm(rotvec_log(matrix_from_quat(pose.q_xyzw) @ r_t.T))))
                )
        return float(np.sqrt(np.mean(np.square(err))))

    raw3, filtered3 = rot_rms(1.0, hide=1), rot_rms(0.85, hide=1)
    assert filtered3 < 0.8 * raw3, (filtered3, raw3)
    assert rot_rms(0.85, hide=None) <= 1.05 * rot_rms(1.0, hide=None)  # no lag bought for it
