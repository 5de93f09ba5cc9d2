"""Initial camera poses from wand observations alone: pairwise essential matrices chained over the camera graph.

Owns `camera_graph` (shared wand frames per camera pair), `relative_pose` (one pair: `cv2.findEssentialMat` +
`recoverPose` on undistorted points, the wand triangulated by `mvcap.geometry.triangulate_dlt`, metric scale
from the wand length), `initial_rig` (a maximum spanning tree of the graph by shared frames, poses chained from
its root) and `check_links` (refuses a camera that shares too few frames with the others, saying what to
capture). Not here: refinement (`calibration.bundle`).

Deterministic: RANSAC is seeded with `cv2.setRNGSeed`, edges are visited in a fixed order and ties broken by
camera index, so the same observations always give the same rig.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from calibration.wand import WandSpec
from mvcap.errors import CalibrationError
from mvcap.geometry import Camera, FloatArray, Rig, triangulate_dlt

RANSAC_SEED = 20240611
MIN_SHARED_FRAMES = 15


def seen_full(uv_px: FloatArray) -> NDArray[np.bool_]:
    """(F, C): the camera saw every marker of the wand in the frame. `uv_px` is (F, C, K, 2)."""
    return np.asarray(np.all(np.isfinite(uv_px[..., 0]), axis=2), dtype=np.bool_)


def camera_graph(uv_px: FloatArray) -> NDArray[np.int64]:
    """Shared full-wand frames per camera pair, (C, C) symmetric, zero diagonal."""
    seen = seen_full(uv_px).astype(np.int64)
    shared = seen.T @ seen
    np.fill_diagonal(shared, 0)
    return np.asarray(shared, dtype=np.int64)


def _camera_names(rig: Rig, idx: list[int]) -> str:
    return ", ".join(rig.cameras[i].name for i in idx)


def check_links(rig: Rig, uv_px: FloatArray, min_shared: int = MIN_SHARED_FRAMES) -> None:
    """Raise `CalibrationError` naming every camera not linked to the rest by ≥ `min_shared` frames."""
    shared = camera_graph(uv_px)
    n = len(rig)
    strong = shared >= min_shared
    # Connected component of the best-observed camera over strong edges.
    per_cam = seen_full(uv_px).sum(axis=0)
    root = int(np.argmax(per_cam))
    reached = {root}
    frontier = [root]
    while frontier:
        a = frontier.pop()
        for b in np.flatnonzero(strong[a]):
            if int(b) not in reached:
                reached.add(int(b))
                frontier.append(int(b))
    missing = [i for i in range(n) if i not in reached]
    if missing:
        detail = "; ".join(
            f"{rig.cameras[i].name}: {int(per_cam[i])} wand frames, at most {int(shared[i].max())} shared "
            f"with one other camera"
            for i in missing
        )
        raise CalibrationError(
            f"camera(s) {_camera_names(rig, missing)} share too few wand frames with the rest "
            f"(need ≥ {min_shared} with a linked camera) — {detail}. Wave the wand more in front of camera(s) "
            f"{_camera_names(rig, missing)} where a neighbouring camera sees it too, or check that they are "
            "connected and detect blobs"
        )


@dataclass(frozen=True)
class RelativePose:
    """X_b = R X_a + t_mm; `frames` consistent wand frames, `inliers` share of RANSAC inlier points."""

    R: FloatArray
    t_mm: FloatArray
    frames: int
    inliers: float


def relative_pose(
    cam_a: Camera, cam_b: Camera, uv_a: FloatArray, uv_b: FloatArray, spec: WandSpec
) -> RelativePose:
    """Pose of b relative to a from the wand markers both saw: `uv_a`, `uv_b` (F, K, 2) distorted px."""
    k = spec.n_markers
    xa = cam_a.undistort(uv_a.reshape(-1, 2))
    xb = cam_b.undistort(uv_b.reshape(-1, 2))
    focal = float(np.mean([cam_a.K[0, 0], cam_a.K[1, 1], cam_b.K[0, 0], cam_b.K[1, 1]]))
    cv2.setRNGSeed(RANSAC_SEED)
    E, mask = cv2.findEssentialMat(xa, xb, np.eye(3), cv2.RANSAC, 0.9999, 1.5 / focal)
    if E is None or E.shape != (3, 3):
        raise CalibrationError(
            f"cameras {cam_a.name} and {cam_b.name}: no essential matrix from {uv_a.shape[0]} shared wand "
            "frames (degenerate: wave the wand through more of the volume, not in one plane)"
        )
    _, R, t, pose_mask = cv2.recoverPose(E, xa, xb, np.eye(3), mask=mask.copy())
    inl = pose_mask.ravel() > 0
    P_a = np.hstack([np.eye(3), np.zeros((3, 1))])
    P_b = np.hstack([R, t.reshape(3, 1)])
    X = triangulate_dlt(np.stack([P_a, P_b]), np.stack([xa, xb], axis=1)).reshape(-1, k, 3)  # unit baseline
    good = inl.reshape(-1, k).all(axis=1)
    lengths = np.linalg.norm(X[good, -1] - X[good, 0], axis=1)
    if lengths.size < 5:
        raise CalibrationError(
            f"cameras {cam_a.name} and {cam_b.name}: only {lengths.size} consistent wand frames after RANSAC; "
            "wave the wand more where both see it"
        )
    scale = spec.length_mm / float(np.median(lengths))
    return RelativePose(
        np.asarray(R, np.float64),
        scale * np.asarray(t, np.float64).ravel(),
        int(good.sum()),
        float(inl.mean()),
    )


def _spanning_tree(shared: NDArray[np.int64], min_shared: int) -> list[tuple[int, int]]:
    """Kruskal's maximum spanning tree over edges with ≥ `min_shared` frames; ties broken by index."""
    n = shared.shape[0]
    edges = sorted(
        ((int(shared[a, b]), a, b) for a in range(n) for b in range(a + 1, n) if shared[a, b] >= min_shared),
        key=lambda e: (-e[0], e[1], e[2]),
    )
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    tree = []
    for _, a, b in edges:
        ra, rb = find(a), find(b)
        if ra != rb:
            parent[ra] = rb
            tree.append((a, b))
    return tree


def tree_edges_from(tree: list[tuple[int, int]], root: int) -> list[tuple[int, int]]:
    """The edges of a spanning tree as (placed, next) pairs in breadth-first order from `root`, so that each
    camera is placed from one already placed (deterministic: neighbours in index order)."""
    adjacency: dict[int, list[int]] = {}
    for a, b in tree:
        adjacency.setdefault(a, []).append(b)
        adjacency.setdefault(b, []).append(a)
    order: list[tuple[int, int]] = []
    seen, queue = {root}, [root]
    while queue:
        a = queue.pop(0)
        for b in sorted(adjacency.get(a, [])):
            if b not in seen:
                seen.add(b)
                order.append((a, b))
                queue.append(b)
    return order


def initial_rig(rig: Rig, uv_px: FloatArray, spec: WandSpec, min_shared: int = MIN_SHARED_FRAMES) -> Rig:
    """Poses for every camera of `rig` (its intrinsics are used, its poses ignored), in the root camera's frame.

    The root is the camera that saw the wand in the most frames.
    """
    check_links(rig, uv_px, min_shared)
    shared = camera_graph(uv_px)
    seen = seen_full(uv_px)
    tree = _spanning_tree(shared, min_shared)
    root = int(np.argmax(seen.sum(axis=0)))
    poses: dict[int, tuple[FloatArray, FloatArray]] = {root: (np.eye(3), np.zeros(3))}
    for a, b in tree_edges_from(tree, root):
        both = seen[:, a] & seen[:, b]
        rel = relative_pose(rig.cameras[a], rig.cameras[b], uv_px[both, a], uv_px[both, b], spec)
        Ra, ta = poses[a]
        poses[b] = (rel.R @ Ra, rel.R @ ta + rel.t_mm)  # world→a then a→b
    cams = [c.with_pose(*poses[i]) for i, c in enumerate(rig.cameras)]
    return rig.with_cameras(cams)
