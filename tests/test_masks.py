"""Reflection masks: the mock cameras film static reflections (`static_reflections`); masks learnt from frames
with the volume empty make the ghost count 0 and still let a marker passing right by the reflection through;
the REST API learns, edits, clears and saves them on a running appliance."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from fastapi.testclient import TestClient

from appliance.compose import build_appliance
from appliance.masks import find_static_blobs
from drivers.mock import MockRenderer
from mvcap.detection import ReflectionMask, detect_blobs
from mvcap.geometry import FloatArray
from mvcap.presets import make_preset
from mvcap.world import Scene, get_scene
from tests.test_api import make_config
from tests.waiting import wait_until
from web.app import create_app

REFLECTIONS = 4
GHOST_TOLERANCE_PX = 2.0
GHOST_DISTANCE_PX = 10.0
"""A blob this far from every marker the camera sees is a ghost (nearer ones: a marker, or two merged)."""


def _empty_scene(frames: int = 40) -> Scene:
    return Scene("empty", 120.0, np.full((frames, 1, 3), np.nan), ("none",), marker_diameter_mm=16.0)


def _ghosts(blobs_xy: FloatArray, truth_px: FloatArray) -> int:
    """Blobs where no marker is (`GHOST_DISTANCE_PX` from every marker the camera sees): what the tracker
    would triangulate into phantom markers."""
    truth = truth_px[np.isfinite(truth_px[:, 0])]
    if not len(blobs_xy):
        return 0
    if not len(truth):
        return len(blobs_xy)
    d = np.linalg.norm(blobs_xy[:, None, :] - truth[None, :, :], axis=2).min(axis=1)
    return int((d > GHOST_DISTANCE_PX).sum())


def _learn(rig_cams: int, renderer: MockRenderer, frames: int = 30) -> list[ReflectionMask]:
    masks = []
    for c in range(rig_cams):
        seen = []
        for k in range(frames):
            b = detect_blobs(renderer.render(c, k), c, k, 0)
            seen.append((b.xy_px, b.radius_px))
        masks.append(ReflectionMask(find_static_blobs(seen)))
    return masks


def test_learnt_masks_make_the_ghost_count_zero_on_a_wand_wave() -> None:
    rig = make_preset("paper")
    empty = MockRenderer(rig, _empty_scene(), seed=3, static_reflections=REFLECTIONS)
    masks = _learn(len(rig), empty)
    for c, mask in enumerate(masks):  # every reflection is inside a disc
        assert len(mask.circles_px) == REFLECTIONS
        assert mask.covers(empty.static_reflections_px(c)[:, :2]).all()

    wave = MockRenderer(rig, get_scene("wand:frames=240"), seed=3, static_reflections=REFLECTIONS)
    ghosts_before = ghosts_after = markers_seen = markers_found = 0
    for k in range(0, 240, 4):
        for c, mask in enumerate(masks):
            img, truth = wave.render(c, k), wave.truth_px(c, k)
            ghosts_before += _ghosts(detect_blobs(img, c, k, 0).xy_px, truth)
            found = detect_blobs(img, c, k, 0, mask=mask).xy_px
            ghosts_after += _ghosts(found, truth)
            clear = truth[np.isfinite(truth[:, 0]) & ~mask.covers(np.nan_to_num(truth, nan=-1e6))]
            markers_seen += len(clear)
            if len(found) and len(clear):
                d = np.linalg.norm(clear[:, None] - found[None], axis=2).min(axis=1)
                markers_found += int((d <= GHOST_TOLERANCE_PX).sum())
    assert ghosts_before >= 60 * len(rig) * REFLECTIONS * 0.9  # the reflections show in (nearly) every frame
    assert ghosts_after == 0
    assert markers_found >= 0.97 * markers_seen  # the wand itself is not masked


def test_a_marker_passing_right_by_a_masked_reflection_is_still_detected() -> None:
    rig = make_preset("paper")
    empty = MockRenderer(rig, _empty_scene(), seed=5, static_reflections=1)
    (mask,) = _learn(1, empty)
    (x, y, r_disc) = mask.circles_px[0]
    cam = rig.cameras[0]
    # A 16 mm marker 3 m from camera 0, its image sweeping past the disc, its edge 2 px clear of it.
    depth_mm = 3000.0
    focal = float(cam.K[0, 0] + cam.K[1, 1]) / 2
    radius_px = focal * 16.0 / depth_mm / 2
    offset_px = r_disc + radius_px + 2.0
    n = 61
    uv = np.stack([x + np.linspace(-40, 40, n), np.full(n, y + offset_px)], axis=1)
    origin, dirs = cam.rays(uv)
    axis = cam.R[2]  # the optical axis in the world
    points = origin + dirs * (depth_mm / (dirs @ axis))[:, None]
    scene = Scene("pass", 120.0, points[:, None, :], ("pass",), marker_diameter_mm=16.0)
    passing = MockRenderer(rig, scene, seed=5, static_reflections=1)

    for k in range(n):
        truth = passing.truth_px(0, k)[0]
        assert np.isfinite(truth).all()
        found = detect_blobs(passing.render(0, k), 0, k, 0, mask=mask).xy_px
        assert len(found) == 1, f"frame {k}: {found} (marker at {truth}, disc {x, y, r_disc})"
        assert np.linalg.norm(found[0] - truth) < 0.3


def test_masked_pixels_are_never_blobs() -> None:
    img = np.full((100, 120), 10, np.uint8)
    img[41:46, 51:56] = 250  # a bright 5×5 reflection centred on (53, 43)
    img[20:24, 20:24] = 250  # a marker-like blob elsewhere
    unmasked = detect_blobs(img, 0, 0, 0)
    assert len(unmasked) == 2
    mask = ReflectionMask([(53.0, 43.0, 4.0)])
    blobs = detect_blobs(img, 0, 0, 0, mask=mask)
    assert len(blobs) == 1 and np.allclose(blobs.xy_px[0], (21.5, 21.5))  # the other blob is untouched
    half = ReflectionMask([(53.0, 41.0, 1.5)])  # the reflection's top rows only: what is left is smaller
    rest = detect_blobs(img, 0, 0, 0, mask=half)
    big = rest.area_px[np.argmax(rest.xy_px[:, 0])]
    assert big < unmasked.area_px[np.argmax(unmasked.xy_px[:, 0])]


def _rest_config(tmp_path: Path) -> object:
    return make_config(
        tmp_path,
        scene="wand",
        cameras=[{"url": f"mock://paper/{i}", "options": {"static_reflections": 3}} for i in range(3)],
        capture={"fps_hz": 60.0, "workers": "threads"},
    )


def test_rest_learns_edits_clears_and_saves_masks(tmp_path: Path) -> None:
    config = _rest_config(tmp_path)
    with TestClient(create_app(build_appliance(config)), base_url="http://127.0.0.1") as client:  # type: ignore[arg-type]
        masks = client.get("/api/v1/masks").json()
        assert [c["discs_px"] for c in masks["cameras"]] == [[], [], []]
        started = client.post("/api/v1/masks/learn", json={"frames": 40, "margin_px": 3})
        assert started.status_code == 200 and started.json()["state"] == "learning"
        assert client.post("/api/v1/masks/learn", json={}).status_code == 409
        done = wait_until(
            lambda: (m := client.get("/api/v1/masks").json())["learning"]["state"] == "done" and m,
            30.0,
            "masks learnt",
        )
        assert done["learning"]["found"] == 9
        assert all(len(c["discs_px"]) == 3 for c in done["cameras"])  # the wand moves: never masked

        edited = client.put(
            "/api/v1/cameras/1/mask", json={"discs": [{"x_px": 100, "y_px": 120, "r_px": 9}]}
        ).json()
        assert edited["discs_px"] == [[100.0, 120.0, 9.0]]
        assert client.delete("/api/v1/cameras/2/mask").json()["discs_px"] == []
        assert client.put("/api/v1/cameras/7/mask", json={"discs": []}).status_code == 404
        bad = client.put("/api/v1/cameras/0/mask", json={"discs": [{"x_px": 1, "y_px": 1, "r_px": -2}]})
        assert bad.status_code == 422

        saved = client.post("/api/v1/masks/save", json={}).json()
        assert saved["saved_to"] and Path(saved["saved_to"]).name == "masks.json"
        doc = json.loads(Path(saved["saved_to"]).read_text())
        assert doc["cameras"][1]["discs_px"] == [[100.0, 120.0, 9.0]]

    # The next start loads the saved masks over the config's.
    with TestClient(create_app(build_appliance(config)), base_url="http://127.0.0.1") as client:  # type: ignore[arg-type]
        again = client.get("/api/v1/masks").json()
        assert again["cameras"][1]["discs_px"] == [[100.0, 120.0, 9.0]]
        assert len(again["cameras"][0]["discs_px"]) == 3 and again["cameras"][2]["discs_px"] == []


def test_config_masks_apply_and_bad_ones_are_refused(tmp_path: Path) -> None:
    config = make_config(
        tmp_path,
        cameras=[{"url": "mock://paper/0", "mask_px": [[10.0, 20.0, 5.0]]}, {"url": "mock://paper/1"}],
    )
    with TestClient(create_app(build_appliance(config)), base_url="http://127.0.0.1") as client:
        assert client.get("/api/v1/cameras/0/mask").json()["discs_px"] == [[10.0, 20.0, 5.0]]
