"""The procedural actor: 25 markers of 25 mm on a person walking a circle in the capture volume.

Owns the `walk` scene (120 Hz, 20 s, loops seamlessly) and the `paper` scene (the same actor at the paper's
30 fps, with the scripted occlusion of paper §IV: the tracked marker is lost in cameras a, c and h from frame 15
until it appears again at frame 33). Also gives each marker a surface normal and the body as capsules (head,
torso, upper arms, forearms, thighs, shanks, feet) so that `mvcap.world.visibility` can hide markers behind the
body. Not here: deciding visibility (`mvcap.world.visibility`), rendering pixels (`drivers.mock`).

Frame: Z up, feet on z = 0, the actor about 1.8 m tall, walking counter-clockwise on a circle of 700 mm radius
around the origin, so every marker stays within ±1.2 m (the `paper` preset's default volume). A gait cycle is
20/18 s, a lap 20/3 s, hence 20 s is a whole number of both and the take loops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from mvcap.world import Scene, register_scene

FloatArray = NDArray[np.float64]

WALK_RATE_HZ = 120.0
PAPER_RATE_HZ = 30.0  # paper §IV: 752×480 at 30 F/s
DURATION_S = 20.0
MARKER_DIAMETER_MM = 25.0
PATH_RADIUS_MM = 700.0
LAP_S = DURATION_S / 3
GAIT_CYCLE_S = DURATION_S / 18

# Paper §IV: the marker in the rectangle is lost in cameras a, c, h at frame 15 and seen again at frame 33.
PAPER_TRACKED_LABEL = "STRN"
PAPER_HIDDEN_CAMERAS = ("a", "c", "h")
PAPER_HIDDEN_FRAMES = (15, 33)
# Time into the walk at which the paper take starts: chosen (by `paper_start_ok`, see tests) so that the actor
# faces the camera arc and the tracked marker is naturally visible in all eight cameras over frames 0..40.
PAPER_START_S = 382 / PAPER_RATE_HZ

# Segment lengths (mm) and body radii of the capsules.
THIGH_MM, SHANK_MM = 440.0, 430.0
UPPER_ARM_MM, FOREARM_MM = 300.0, 270.0
HIP_HALF_WIDTH_MM, SHOULDER_HALF_WIDTH_MM = 90.0, 180.0
TORSO_R_MM, HEAD_R_MM = 130.0, 95.0

MARKER_LABELS = (
    "LFHD", "RFHD", "C7", "CLAV", "STRN", "T10", "LSHO", "RSHO", "LELB", "RELB", "LWRA", "RWRA", "LASI",
    "RASI", "SACR", "LTHI", "RTHI", "LKNE", "RKNE", "LANK", "RANK", "LHEE", "RHEE", "LTOE", "RTOE",
)  # fmt: skip


@dataclass(frozen=True)
class _Body:
    """Joint centres of every frame, world mm, each (F, 3); plus the body frame forward/right/up (F, 3)."""

    fwd: FloatArray
    right: FloatArray
    up: FloatArray
    joints: dict[str, FloatArray]

    def at(self, origin: FloatArray, f: float, r: float, u: float) -> FloatArray:
        """`origin` + (forward f, right r, up u) mm in the body frame, (F, 3)."""
        return np.asarray(origin + f * self.fwd + r * self.right + u * self.up, dtype=np.float64)


def _gait(phase: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Hip flexion, knee flexion and foot pitch (rad) over the gait phase (cycles); 0 = heel strike."""
    w = 2 * np.pi * phase
    hip = np.radians(16.0) * np.cos(w)
    # The knee bends in early stance (loading) and much more in swing (phase 0.6..1).
    knee = np.radians(8.0) + np.radians(12.0) * np.exp(-(((phase % 1) - 0.15) ** 2) / 0.004)
    knee = knee + np.radians(55.0) * np.exp(-(((phase % 1) - 0.72) ** 2) / 0.008)
    pitch = np.radians(-12.0) * np.exp(-(((phase % 1) - 0.6) ** 2) / 0.004)  # toe-off
    return hip, knee, pitch


def _path(t_s: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Ground point under the pelvis (F, 3) and walking direction (F, 3) on the circle."""
    theta = 2 * np.pi * t_s / LAP_S
    ground = np.stack(
        [PATH_RADIUS_MM * np.cos(theta), PATH_RADIUS_MM * np.sin(theta), np.zeros_like(theta)], 1
    )
    fwd = np.stack([-np.sin(theta), np.cos(theta), np.zeros_like(theta)], 1)
    return ground, fwd


def _leg(b: _Body, hip: FloatArray, phase: FloatArray, side: float) -> dict[str, FloatArray]:
    """Knee, ankle, heel and toe sole points of one leg, in the sagittal plane through `hip`."""
    flex, knee_flex, pitch = _gait(phase)
    shank = flex - knee_flex
    knee = hip + THIGH_MM * (np.sin(flex)[:, None] * b.fwd - np.cos(flex)[:, None] * b.up)
    ankle = knee + SHANK_MM * (np.sin(shank)[:, None] * b.fwd - np.cos(shank)[:, None] * b.up)
    foot = pitch + 0.3 * shank
    toe_dir = np.cos(foot)[:, None] * b.fwd + np.sin(foot)[:, None] * b.up
    down = -np.sin(foot)[:, None] * b.fwd + np.cos(foot)[:, None] * b.up
    key = "R" if side > 0 else "L"
    return {
        f"{key}knee": knee,
        f"{key}ankle": ankle,
        f"{key}heel": ankle - 60.0 * toe_dir - 75.0 * down,
        f"{key}toe": ankle + 150.0 * toe_dir - 75.0 * down,
    }


def _arm(b: _Body, shoulder: FloatArray, phase: FloatArray, side: float) -> dict[str, FloatArray]:
    """Elbow and wrist of one arm, swinging against the leg of the same side."""
    swing = -np.radians(20.0) * np.cos(2 * np.pi * phase)
    elbow_flex = np.radians(20.0) + np.radians(12.0) * (1 + np.cos(2 * np.pi * phase + np.pi)) / 2
    abd = math.radians(8.0)
    lateral = side * math.sin(abd) * b.right

    def direction(angle: FloatArray) -> FloatArray:
        return np.asarray(
            np.sin(angle)[:, None] * b.fwd * math.cos(abd)
            + lateral
            - np.cos(angle)[:, None] * b.up * math.cos(abd)
        )

    elbow = shoulder + UPPER_ARM_MM * direction(swing)
    wrist = elbow + FOREARM_MM * direction(swing + elbow_flex)
    key = "R" if side > 0 else "L"
    return {f"{key}elbow": elbow, f"{key}wrist": wrist}


def _body(t_s: FloatArray) -> _Body:
    ground, fwd = _path(t_s)
    up = np.tile([0.0, 0.0, 1.0], (t_s.size, 1))
    b = _Body(fwd, np.cross(fwd, up), up, {})
    phase = t_s / GAIT_CYCLE_S
    pelvis = b.at(ground, 0.0, 0.0, 950.0)
    j = b.joints
    j["pelvis"] = pelvis
    j["neck"] = b.at(pelvis, 25.0, 0.0, 500.0)  # slight forward lean
    j["head"] = b.at(pelvis, 45.0, 0.0, 700.0)
    for side, leg_phase in ((1.0, phase), (-1.0, phase + 0.5)):
        key = "R" if side > 0 else "L"
        j[f"{key}hip"] = b.at(pelvis, 0.0, side * HIP_HALF_WIDTH_MM, -20.0)
        j.update(_leg(b, j[f"{key}hip"], leg_phase, side))
        j[f"{key}shoulder"] = b.at(j["neck"], 0.0, side * SHOULDER_HALF_WIDTH_MM, -40.0)
        j.update(_arm(b, j[f"{key}shoulder"], leg_phase, side))
    # Stand on the ground: the lowest sole point of each frame touches z = 0 (gives the natural bob).
    soles = np.stack([j["Rheel"], j["Rtoe"], j["Lheel"], j["Ltoe"]])[:, :, 2]
    lift = -soles.min(axis=0)
    for name in j:
        j[name] = j[name] + lift[:, None] * up
    return b


# (parent capsule, joint, forward, right, up offsets in mm; "right" is mirrored for the left side)
_MARKERS: dict[str, tuple[str, str, float, float, float]] = {
    "LFHD": ("head", "head", 90.0, -50.0, 40.0),
    "RFHD": ("head", "head", 90.0, 50.0, 40.0),
    "C7": ("torso", "neck", -TORSO_R_MM - 20.0, 0.0, 0.0),
    "CLAV": ("torso", "neck", TORSO_R_MM + 15.0, 0.0, -40.0),
    "STRN": ("torso", "neck", TORSO_R_MM + 20.0, 0.0, -220.0),
    "T10": ("torso", "neck", -TORSO_R_MM - 40.0, 0.0, -260.0),
    "LSHO": ("torso", "Lshoulder", 0.0, -20.0, 62.0),
    "RSHO": ("torso", "Rshoulder", 0.0, 20.0, 62.0),
    "LASI": ("torso", "pelvis", 110.0, -120.0, 40.0),
    "RASI": ("torso", "pelvis", 110.0, 120.0, 40.0),
    "SACR": ("torso", "pelvis", -TORSO_R_MM - 20.0, 0.0, 30.0),
}
_LIMB_MARKERS: dict[str, tuple[str, str, str, float, float]] = {
    # label: (capsule, joint from, joint to, fraction along, lateral offset mm)
    "ELB": ("upper_arm", "shoulder", "elbow", 1.0, 62.0),
    "WRA": ("forearm", "elbow", "wrist", 1.0, 52.0),
    "THI": ("thigh", "hip", "knee", 0.55, 85.0),
    "KNE": ("shank", "knee", "ankle", 0.0, 66.0),
    "ANK": ("shank", "knee", "ankle", 1.0, 48.0),
}


def _capsules(b: _Body) -> tuple[FloatArray, FloatArray, list[str]]:
    """Body capsules (F, K, 2, 3), radii (K,), names (K,)."""
    j = b.joints
    caps: list[tuple[str, FloatArray, FloatArray, float]] = [
        ("head", j["head"], j["head"], HEAD_R_MM),
        ("torso", b.at(j["pelvis"], 0.0, 0.0, 40.0), b.at(j["neck"], 0.0, 0.0, -80.0), TORSO_R_MM),
    ]
    for k in "LR":
        knee, ankle = j[f"{k}knee"], j[f"{k}ankle"]
        caps += [
            (f"{k}upper_arm", j[f"{k}shoulder"], j[f"{k}elbow"], 45.0),
            (f"{k}forearm", j[f"{k}elbow"], j[f"{k}wrist"], 36.0),
            (f"{k}thigh", j[f"{k}hip"], knee + 0.2 * (j[f"{k}hip"] - knee), 65.0),
            (f"{k}shank", knee, ankle + 0.14 * (knee - ankle), 47.0),
            (f"{k}foot", j[f"{k}heel"] + 40 * b.up, j[f"{k}toe"] + 30 * b.up, 32.0),
        ]
    seg = np.stack([np.stack([a, c], axis=1) for _, a, c, _ in caps], axis=1)
    return seg, np.array([r for *_, r in caps]), [n for n, *_ in caps]


def _place_markers(b: _Body) -> tuple[FloatArray, FloatArray]:
    """Marker positions (F, 25, 3) and outward unit normals (F, 25, 3)."""
    j = b.joints
    pos: dict[str, FloatArray] = {}
    foot: dict[str, FloatArray] = {}
    for label, (_, joint, f, r, u) in _MARKERS.items():
        pos[label] = b.at(j[joint], f, r, u)
    for side, k in ((1.0, "R"), (-1.0, "L")):
        for suffix, (_, j0, j1, frac, lat) in _LIMB_MARKERS.items():
            point = j[f"{k}{j0}"] + frac * (j[f"{k}{j1}"] - j[f"{k}{j0}"])
            pos[f"{k}{suffix}"] = b.at(point, 0.0, side * lat, 0.0)
        toe_dir = j[f"{k}toe"] - j[f"{k}heel"]
        toe_dir /= np.linalg.norm(toe_dir, axis=1, keepdims=True)
        pos[f"{k}HEE"] = j[f"{k}heel"] + 40.0 * b.up - 48.0 * toe_dir
        pos[f"{k}TOE"] = j[f"{k}toe"] + 88.0 * b.up - 30.0 * toe_dir
        foot[k] = toe_dir
    positions = np.stack([pos[label] for label in MARKER_LABELS], axis=1)
    return positions, _normals(b, positions)


def _normals(b: _Body, positions: FloatArray) -> FloatArray:
    """Outward normals: from the closest point of the marker's parent capsule axis to the marker."""
    segs, _, names = _capsules(b)
    parent = []
    for label in MARKER_LABELS:
        if label in _MARKERS:
            parent.append(names.index(_MARKERS[label][0]))
        elif label[1:] in ("HEE", "TOE"):
            parent.append(names.index(f"{label[0]}foot"))
        else:
            parent.append(names.index(f"{label[0]}{_LIMB_MARKERS[label[1:]][0]}"))
    a = segs[:, parent, 0]
    d = segs[:, parent, 1] - a
    denom = np.maximum(np.einsum("fmi,fmi->fm", d, d), 1e-9)
    s = np.clip(np.einsum("fmi,fmi->fm", positions - a, d) / denom, 0.0, 1.0)
    n = positions - (a + s[..., None] * d)
    return np.asarray(n / np.linalg.norm(n, axis=2, keepdims=True), dtype=np.float64)


def actor_scene(name: str, rate_hz: float, n_frames: int, start_s: float = 0.0) -> Scene:
    """The walking actor sampled at `rate_hz` from `start_s` on (the take is periodic over 20 s)."""
    t_s = start_s + np.arange(n_frames) / rate_hz
    b = _body(t_s)
    positions, normals = _place_markers(b)
    caps, radii, cap_names = _capsules(b)
    return Scene(
        name=name,
        rate_hz=rate_hz,
        positions_mm=positions,
        labels=MARKER_LABELS,
        marker_diameter_mm=MARKER_DIAMETER_MM,
        up_axis="z",
        normals=normals,
        capsules_mm=caps,
        capsule_radii_mm=radii,
        meta={"source": "procedural actor", "capsule_names": cap_names, "loop": True},
    )


def walk_scene(arg: str = "", seed: int = 0, rate_hz: float = WALK_RATE_HZ) -> Scene:
    """`walk`: 20 s at 120 Hz (2400 frames), or at `rate_hz`. The motion is deterministic; `seed` is for the
    renderer's noise."""
    return actor_scene("walk", rate_hz, round(DURATION_S * rate_hz))


def paper_scene(arg: str = "", seed: int = 0) -> Scene:
    """`paper`: the walk at 30 fps with paper §IV's scripted occlusion of the tracked marker (sternum).

    The marker is hidden from cameras a, c, h for scene frames 15 ≤ k < 33 (`Scene.hidden`) and stays
    visible in b, d, e, f, g, so the fusion has to fall back on temporary pairs (paper Table II).
    """
    base = actor_scene("paper", PAPER_RATE_HZ, round(DURATION_S * PAPER_RATE_HZ), PAPER_START_S)
    tracked = MARKER_LABELS.index(PAPER_TRACKED_LABEL)
    hidden: dict[tuple[int, str], tuple[tuple[int, int], ...]] = {
        (tracked, cam): (PAPER_HIDDEN_FRAMES,) for cam in PAPER_HIDDEN_CAMERAS
    }
    meta = dict(base.meta)
    meta.update(
        tracked_marker=tracked,
        tracked_label=PAPER_TRACKED_LABEL,
        hidden_cameras=list(PAPER_HIDDEN_CAMERAS),
        hidden_frames=list(PAPER_HIDDEN_FRAMES),
        loop=False,
    )
    return Scene(
        name="paper",
        rate_hz=base.rate_hz,
        positions_mm=base.positions_mm,
        labels=base.labels,
        marker_diameter_mm=base.marker_diameter_mm,
        up_axis="z",
        normals=base.normals,
        capsules_mm=base.capsules_mm,
        capsule_radii_mm=base.capsule_radii_mm,
        hidden=hidden,
        meta=meta,
    )


register_scene("walk", walk_scene, walk_scene)
register_scene("paper", paper_scene)
