"""Scenes (procedural actor, paper scenario, real C3D / TRC files) and the natural occlusion model."""

from __future__ import annotations

from pathlib import Path

import ezc3d
import numpy as np
import pytest

from mvcap.errors import ConfigError, DataFileError
from mvcap.presets import make_preset
from mvcap.rigfile import save_rig
from mvcap.world import get_scene, resolve_rig
from mvcap.world.visibility import visibility, visible_mask

DATA = Path(__file__).parent / "data" / "c3d"
WALKING = DATA / "Walking_Hybrid_1_1.c3d"
CMU = DATA / "85_02.c3d"


def _raw_points(path: Path) -> np.ndarray:
    """ezc3d's own reading, (F, M, 3)."""
    return np.transpose(np.asarray(ezc3d.c3d(str(path))["data"]["points"])[:3], (2, 1, 0))


def test_walking_c3d_keeps_real_gaps_as_nan_and_coordinates_in_mm() -> None:
    scene = get_scene(f"c3d:{WALKING}")
    assert (scene.n_frames, scene.n_markers, scene.rate_hz, scene.up_axis) == (672, 25, 240.0, "z")
    assert scene.labels[:3] == ("R_ASIS", "L_ASIS", "SACRUM")
    present = np.all(np.isfinite(scene.positions_mm), axis=2)
    assert present.mean() == pytest.approx(0.77, abs=0.01)
    raw = _raw_points(WALKING)
    gap = np.all(raw == 0.0, axis=2)
    assert gap.any()
    assert np.isnan(scene.positions_mm[gap]).all()  # a gap is NaN, never a marker at the origin
    np.testing.assert_array_equal(scene.positions_mm[~gap], raw[~gap])  # the file's own mm, untouched
    # the longest real gap inside a trajectory (72 frames) survives
    longest = 0
    for m in range(scene.n_markers):
        seen = np.flatnonzero(present[:, m])
        longest = max(longest, _longest_run(~present[seen[0] : seen[-1] + 1, m]))
    assert longest == 72


def _longest_run(flags: np.ndarray) -> int:
    best = run = 0
    for f in flags.tolist():
        run = run + 1 if f else 0
        best = max(best, run)
    return best


def test_cmu_c3d_loads_every_marker() -> None:
    scene = get_scene(f"c3d:{CMU}")
    assert (scene.n_frames, scene.n_markers, scene.rate_hz) == (810, 41, 120.0)
    assert scene.labels[0] == "Male:LFWT"
    assert np.isfinite(scene.positions_mm).all()
    np.testing.assert_allclose(scene.positions_mm[400, 7], _raw_points(CMU)[400, 7])
    lo, hi = scene.bbox_mm()
    assert hi[2] - lo[2] > 1500  # a person, in mm


def test_trc_in_metres_reads_back_in_mm_with_empty_cells_as_gaps(tmp_path: Path) -> None:
    src = get_scene(f"c3d:{WALKING}")
    pos = src.positions_mm[:50, :4]
    names = src.labels[:4]
    lines = [
        "PathFileType\t4\t(X/Y/Z)\ttest.trc",
        "DataRate\tCameraRate\tNumFrames\tNumMarkers\tUnits\tOrigDataRate\tOrigDataStartFrame\tOrigNumFrames",
        "240\t240\t50\t4\tm\t240\t1\t50",
        "Frame#\tTime\t" + "\t\t\t".join(names),
        "\t\t" + "\t".join(f"X{i + 1}\tY{i + 1}\tZ{i + 1}" for i in range(4)),
        "",
    ]
    for f in range(50):
        cells = ["" if not np.isfinite(v) else f"{v / 1000:.6f}" for v in pos[f].ravel()]
        lines.append(f"{f + 1}\t{f / 240:.5f}\t" + "\t".join(cells))
    path = tmp_path / "test.trc"
    path.write_text("\n".join(lines) + "\n")
    scene = get_scene(f"trc:{path}")
    assert scene.labels == names and scene.rate_hz == 240.0 and scene.n_frames == 50
    np.testing.assert_allclose(scene.positions_mm, pos, atol=1e-3, equal_nan=True)


def test_bad_scene_files_name_the_file(tmp_path: Path) -> None:
    with pytest.raises(DataFileError, match="no such C3D file"):
        get_scene(f"c3d:{tmp_path / 'missing.c3d'}")
    junk = tmp_path / "junk.c3d"
    junk.write_bytes(b"not a c3d file at all" * 10)
    with pytest.raises(DataFileError, match=r"junk\.c3d"):
        get_scene(f"c3d:{junk}")
    bad_trc = tmp_path / "bad.trc"
    bad_trc.write_text("hello\n")
    with pytest.raises(DataFileError, match="not a TRC file"):
        get_scene(f"trc:{bad_trc}")
    with pytest.raises(ConfigError, match="unknown scene"):
        get_scene("dance")


def test_walk_is_a_person_walking_inside_the_paper_volume() -> None:
    scene = get_scene("walk")
    assert scene.n_frames >= 600 and scene.n_markers == 25 and scene.marker_diameter_mm == 25.0
    pos = scene.positions_mm
    assert np.isfinite(pos).all()
    assert np.abs(pos[..., :2]).max() < 1200
    assert pos[..., 2].min() > 0 and 1650 < pos[..., 2].max() < 1900
    dist = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=3)
    dist[:, np.eye(25, dtype=bool)] = np.inf
    assert np.mean(dist.min(axis=2) >= 40) > 0.95  # a real marker set: markers well apart
    # limbs swing: wrists and ankles travel much further than the body's own circle would move them
    lwra, lank = scene.labels.index("LWRA"), scene.labels.index("LANK")
    speed = np.linalg.norm(np.diff(pos, axis=0), axis=2) * scene.rate_hz
    assert speed[:, lank].max() > 2 * np.median(speed[:, scene.labels.index("STRN")])
    assert speed[:, lwra].std() > 50
    # loops: the last frame leads smoothly into the first
    step = np.linalg.norm(pos[1] - pos[0], axis=1).max()
    assert np.linalg.norm(pos[0] - pos[-1], axis=1).max() < 2 * step


def test_walk_markers_drop_out_of_some_cameras_only() -> None:
    scene = get_scene("walk")
    rig = make_preset("paper")
    frames = np.arange(0, scene.n_frames, 10)
    vis, uv = visibility(scene, rig, frames)
    seen_by = vis.sum(axis=1)  # (F', M)
    assert ((seen_by > 0) & (seen_by < len(rig))).mean() > 0.3  # partial occlusion is common
    assert (seen_by == len(rig)).any()
    assert np.isnan(uv[~vis]).all() and np.isfinite(uv[vis]).all()
    # Front and back markers take turns as the actor walks round: the chest (STRN) and the neck's back (C7)
    # are each seen by every camera at times, yet rarely both at once (only when seen from the side).
    c7, strn = scene.labels.index("C7"), scene.labels.index("STRN")
    assert vis[:, :, c7].any(axis=0).all() and vis[:, :, strn].any(axis=0).all()
    assert (vis[:, :, c7] & vis[:, :, strn]).mean() < 0.25
    assert visible_mask(scene, rig, 0).shape == (8, 25)


def test_body_capsules_hide_markers_that_face_the_camera() -> None:
    """Some hidden markers face the camera: the arm, leg or torso is in the way (not just the normal test)."""
    from mvcap.world import Scene
    from mvcap.world.visibility import VisibilityConfig

    scene = get_scene("walk")
    rig = make_preset("paper")
    frames = np.arange(0, scene.n_frames, 20)
    vis, _ = visibility(scene, rig, frames)
    no_body = Scene(scene.name, scene.rate_hz, scene.positions_mm, scene.labels, normals=scene.normals)
    vis_normals_only, _ = visibility(no_body, rig, frames, config=VisibilityConfig())
    assert (vis_normals_only & ~vis).sum() > 0.02 * vis.sum()
    assert not (vis & ~vis_normals_only).any()


def test_paper_scene_loses_the_tracked_marker_in_a_c_h_from_frame_15_to_32() -> None:
    scene = get_scene("paper")
    rig = make_preset("paper")
    m = int(scene.meta["tracked_marker"])  # type: ignore[call-overload]
    assert scene.rate_hz == 30.0
    vis, _ = visibility(scene, rig, np.arange(40))
    tracked = vis[:, :, m]  # (40, 8)
    hidden_cams = [rig.index(c) for c in "ach"]
    other_cams = [rig.index(c) for c in "bdefg"]
    assert tracked[0].all()  # paper Fig. 3: visible in all cameras at the 1st frame
    assert tracked[14, hidden_cams].all()
    assert not tracked[15:33][:, hidden_cams].any()  # Fig. 4: lost in (a), (c), (h)
    assert tracked[15:33][:, other_cams].all()  # ... but b, d, e, f, g still see it
    assert tracked[33, hidden_cams].all()  # Fig. 5: appears again at the 33rd frame


def test_c3d_scene_gets_an_estimated_body_that_occludes() -> None:
    scene = get_scene(f"c3d:{CMU}")
    assert scene.body_axis_mm is not None and scene.body_radius_mm > 50
    rig = make_preset("ring", *scene.bbox_mm(), up_axis="z")
    vis, _ = visibility(scene, rig, np.arange(0, scene.n_frames, 20))
    seen_by = vis.sum(axis=1)
    assert ((seen_by > 0) & (seen_by < len(rig))).mean() > 0.5  # ring cameras behind the body lose markers
    assert (seen_by >= 2).mean() > 0.9  # ... but nearly every marker is still seen by a pair


def test_resolve_rig_places_presets_around_file_scenes_and_reads_rig_files(tmp_path: Path) -> None:
    """The rig a config names, for real and mock cameras alike: a preset (around a file's motion) or JSON."""
    walk = get_scene("walk")
    default = make_preset("paper")
    assert np.allclose(resolve_rig("paper", walk).cameras[3].center_mm, default.cameras[3].center_mm)
    cmu = get_scene(f"c3d:{CMU}")
    placed = resolve_rig("ring", cmu)
    lo, hi = cmu.bbox_mm()
    centre = np.mean([c.center_mm for c in placed.cameras], axis=0)
    up = "xyz".index(placed.up_axis)
    horizontal = [i for i in range(3) if i != up]
    assert np.allclose(centre[horizontal], ((lo + hi) / 2)[horizontal], atol=1.0)  # ringed around the motion
    save_rig(default, tmp_path / "studio.json")
    from_file = resolve_rig(str(tmp_path / "studio.json"), walk)
    assert [c.name for c in from_file.cameras] == [c.name for c in default.cameras]
    with pytest.raises(ConfigError, match="not a preset"):
        resolve_rig("studio", walk)
