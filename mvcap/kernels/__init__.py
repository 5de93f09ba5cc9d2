"""The compiled hot path: typed wrappers of the numba kernels, and the choice between them and NumPy.

Owns which backend runs the per-frame-set work and the typed entry points the stages call:
- detection of one frame (`detect_frame`: components and every blob, the batched and the slow path's);
- undistortion of many cameras' points (`undistort`, Newton per point);
- the conditioned N-view DLT with its Gauss–Newton step and covariance (`triangulate`), and `nview`'s N-view
  triangulation with outlier rejection, Step 4 (`triangulate_views`), and the cross lines of its new
  candidates' ray pairs, Step 6a (`ray_pairs`);
- `nview`'s projection of its tracked markers with the Jacobians (`project_gate`), its gating and per-camera
  assignment, Steps 2–3 (`gate_assign`), and its blobs that hold two markers
  (`double_blobs`);
- `nview`'s constant-velocity Kalman filter, predict and update (`kf_predict`, `kf_update`);
- the paper's α-β filter, Eqs. (2)–(7) (`ab_predict`, `ab_update`);
- nview's re-identification: the pairs' distance statistics, the lost markers carried by their rigid
  partners and the marker-set cost of a candidate (`pair_stats`, `follow_anchors`, `rigid_cost`);
- the mock camera's blob stamps, max-blended into its frame (`draw_stamps`; `drivers.mock`);
- the post-fusion stages (`_numba_post`): the rigid bodies' batched gate and fit and their SE(3) filter update
  (`rigid_gate`, `rigid_correct`; the usual frame set whole: `rigid_track`), the labeller's rigid-pair check
  and swap costs (`label_check`, `pair_costs`, `label_swaps`, `turn_costs`), its tables and segment scales
  (`label_tables`, `label_scales`) and a segment's placements from its triangles (`label_predict`).
The NumPy implementations in `mvcap.detection`, `mvcap.geometry`, `fusion.nview`, `fusion.filter`,
`fusion.rigid` and `fusion.labeling` stay the reference: each of them asks `active()` and, when it is False, runs its own code; `tests/test_kernels.py` holds
the two equal.

Backend: `MVCAP_KERNELS=numpy|numba` (default numba when it imports, else numpy). JIT compilation never happens
in the live path: the kernels are compiled with `cache=True` into `cache_dir()` (`NUMBA_CACHE_DIR`, else under
the virtual environment, else `$XDG_CACHE_HOME/mvcap/numba`) and `warm_up()` loads or compiles every one of
them; the appliance calls it at start and `./dev` at install. Not here: the algorithms' logic (the callers).
"""

from __future__ import annotations

import contextlib
import importlib.util
import logging
import os
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from mvcap.errors import ConfigError

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]
BoolArray = NDArray[np.bool_]

log = logging.getLogger(__name__)

BACKENDS = ("numpy", "numba")
ENV = "MVCAP_KERNELS"


def cache_dir() -> Path:
    """Where numba keeps the compiled kernels: `NUMBA_CACHE_DIR`, else `<venv>/var/cache/mvcap-numba` in a
    virtual environment, else `$XDG_CACHE_HOME/mvcap/numba` (default `~/.cache/mvcap/numba`)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        return Path(env)
    if sys.prefix != sys.base_prefix and os.access(sys.prefix, os.W_OK):
        return Path(sys.prefix) / "var" / "cache" / "mvcap-numba"
    xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(xdg) / "mvcap" / "numba"


os.environ.setdefault("NUMBA_CACHE_DIR", str(cache_dir()))  # read by numba at its import, below


def _initial_backend() -> str:
    want = os.environ.get(ENV, "").strip().lower()
    if want and want not in BACKENDS:
        raise ConfigError(
            f"{ENV}={want!r}: choose one of {', '.join(BACKENDS)} (or leave it unset for numba)"
        )
    if want == "numpy":
        return "numpy"
    if importlib.util.find_spec("numba") is None:
        if want == "numba":
            raise ConfigError(f"{ENV}=numba but numba is not installed: pip install 'numba>=0.68,<0.69'")
        return "numpy"
    return "numba"


_backend = _initial_backend()
_warm = False  # set by `warm_up`: until then the NumPy reference runs, so nothing compiles in the live path
_warm_lock = threading.Lock()
_warm_thread: threading.Thread | None = None
_jit: Any = None  # mvcap.kernels._numba, imported on first use (numba's import takes a few hundred ms)
_jit_post: Any = None  # mvcap.kernels._numba_post (rigid bodies, labelling), likewise


def backend() -> str:
    """The backend in use: "numba" or "numpy"."""
    return _backend


def active() -> bool:
    """True when the compiled kernels run (the callers then skip their NumPy reference): the numba backend,
    once `warm_up` has loaded every kernel. Before that the reference runs; the results are the same."""
    return _warm and _backend == "numba"


def set_backend(name: str) -> None:
    """Switch the backend for this process ("numpy" or "numba"); ConfigError naming the choices otherwise."""
    global _backend  # noqa: PLW0603  (one process-wide switch, as the environment variable sets it)
    if name not in BACKENDS:
        raise ConfigError(f"kernel backend {name!r}: choose one of {', '.join(BACKENDS)}")
    if name == "numba" and importlib.util.find_spec("numba") is None:
        raise ConfigError("kernel backend numba: numba is not installed: pip install 'numba>=0.68,<0.69'")
    _backend = name


@contextlib.contextmanager
def use(name: str) -> Iterator[None]:
    """Run a block with backend `name`, then restore the previous one (tests and the benchmark compare)."""
    before = _backend
    set_backend(name)
    try:
        yield
    finally:
        set_backend(before)


def _k() -> Any:
    global _jit  # noqa: PLW0603  (a lazy import)
    if _jit is None:
        from numba.core import config

        config.CACHE_DIR = os.environ["NUMBA_CACHE_DIR"]  # type: ignore[attr-defined]  # if imported before us
        from mvcap.kernels import _numba

        _jit = _numba
    return _jit


def _kp() -> Any:
    global _jit_post  # noqa: PLW0603  (a lazy import)
    if _jit_post is None:
        _k()  # numba's cache directory set first
        from mvcap.kernels import _numba_post

        _jit_post = _numba_post
    return _jit_post


# -- detection ----------------------------------------------------------------------------------------------
class DetectedFrame(NamedTuple):
    """`detect_frame`'s result: the blobs sorted by y then x, as `mvcap.messages.Blobs2D` holds them (`xy_px`
    (K, 2), `moments_px2` (K, 3), the rest (K,)); `nested` whether a
    blob's box lies strictly inside another's (it may sit in the other's hole, which external contours never
    see: the caller runs the reference)."""

    xy_px: FloatArray
    area_px: FloatArray
    radius_px: FloatArray
    roundness: FloatArray
    peak: FloatArray
    merged: BoolArray
    moments_px2: FloatArray
    peak_count: IntArray
    nested: bool


def detect_frame(
    img: NDArray[np.uint8],
    threshold: int,
    background: float | None,
    noise_sigma: float | None,
    floor_sigmas: float,
    roi_pad_px: int,
    areas_px: tuple[float, float],
    elongations: tuple[float, float, float, float],
) -> DetectedFrame:
    """The blobs of a C-contiguous (H, W) uint8 frame in one call (`mvcap.detection`'s `_prepare`,
    `_select`, `_fast_blobs` and `_one_blob`): threshold, 8-connected components, the weight floor, the batched
    blobs on fixed windows and the slow path's on their own ROI. `areas_px` min, max; `elongations` max,
    merge, split, max split."""
    fixed = background is not None and noise_sigma is not None
    bg = np.nan if background is None else float(background)
    sigma = np.nan if noise_sigma is None else float(noise_sigma)
    height, width = img.shape
    words = img[:, : width - width % 8].view(np.uint64) if width % 8 == 0 and width else None
    if words is None or not words.flags.aligned:  # bytes only, in an array of the type warm_up loaded
        words = np.zeros((height, 0), np.uint64)
        words.flags.writeable = img.flags.writeable
    cfg = _DETECT_CFG.get((areas_px, elongations))
    if cfg is None:
        cfg = _DETECT_CFG[(areas_px, elongations)] = np.array([*areas_px, *elongations], np.float64)
    args = (int(threshold), fixed, bg, sigma, float(floor_sigmas), int(roi_pad_px), cfg)
    buf = _RUNS.buf
    out = _k().detect(img, words, buf, *args)
    if not out[9]:  # more runs than the buffer: every one fits in the bigger one
        buf = _RUNS.buf = np.empty((height * (width // 2 + 1), 3), np.int32)
        out = _k().detect(img, words, buf, *args)
    return DetectedFrame(*out[:9])


_DETECT_CFG: dict[tuple[tuple[float, float], tuple[float, float, float, float]], FloatArray] = {}


class _RunsBuffer(threading.local):
    """Per-thread buffer of a frame's runs (y, x0, x1), reused frame to frame; grown when a frame needs it."""

    def __init__(self) -> None:
        self.buf: NDArray[np.int32] = np.empty((8192, 3), np.int32)


_RUNS = _RunsBuffer()


# -- undistortion ---------------------------------------------------------------------------------------------
def undistort(
    xd: FloatArray, yd: FloatArray, cam: IntArray, dist: FloatArray, general: bool, min_iter: int
) -> FloatArray | None:
    """Ideal normalised (x, y) (2, M) of the distorted normalised x_d, y_d (M,) (finite) of the cameras `cam`
    (M,) with OpenCV coefficients `dist` (C, 8); Newton per point, convergence tested from iteration `min_iter`
    on (`general`: the 2-D Newton of a model with tangential or rational terms). None if some point did not
    converge (the caller then takes its reference path)."""
    out = np.empty((2, len(xd)))
    ok = _k().undistort(
        np.ascontiguousarray(xd, dtype=np.float64),
        np.ascontiguousarray(yd, dtype=np.float64),
        np.ascontiguousarray(cam, dtype=np.int64),
        np.ascontiguousarray(dist, dtype=np.float64),
        bool(general),
        int(min_iter),
        out,
    )
    return out if ok else None


# -- triangulation ------------------------------------------------------------------------------------------
_NO_WEIGHTS = np.zeros((0, 0))
_NO_COV = np.zeros((0, 3, 3))


def triangulate(
    constants: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    coef: FloatArray,
    conditioning: tuple[float, FloatArray],
    refine: bool,
    weights: FloatArray | None = None,
    ridge: float = 0.0,
) -> tuple[FloatArray, FloatArray | None]:
    """Points (N, 3) mm from the coefficients (5, V, N) of `mvcap.geometry.Triangulator`, whose `constants`
    are its DLT (10, 5V) and Gauss–Newton hess (6, 5V), grad (3, 4V) and rows (3V, 4), and `conditioning` its
    spread (mm) and centre (3,) mm. `refine`: one Gauss–Newton step; with `weights` (N, V) (1/px²) a weighted
    one, and then the covariances (N, 3, 3) mm² too (`ridge` on the conditioned diagonal)."""
    dlt, hess_c, grad_c, rows = constants
    spread, centre = conditioning
    n = coef.shape[2]
    out = np.empty((n, 3))
    mode = 0 if not refine else 1 if weights is None else 2
    cov = np.empty((n, 3, 3)) if mode == 2 else _NO_COV
    w = np.ascontiguousarray(weights, dtype=np.float64) if weights is not None else _NO_WEIGHTS
    _k().triangulate(
        dlt,
        np.ascontiguousarray(coef),
        w,
        hess_c,
        grad_c,
        rows,
        mode,
        float(ridge),
        float(spread),
        centre,
        out,
        cov,
    )
    return out, (cov if mode == 2 else None)


def triangulate_views(
    uv: FloatArray,
    used: BoolArray,
    weights: tuple[FloatArray, FloatArray],
    min_keep: int,
    triangulator: tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, float, float, FloatArray],
    projection: tuple[FloatArray, ...],
) -> tuple[FloatArray, BoolArray, FloatArray, FloatArray]:
    """`fusion.nview.views.triangulate_views` without a prior: points (K) seen in views uv (K, C, 2) px,
    `used` (K, C), `weights` their inverse variances (K, C) 1/px² and thresholds (K, C) px. `triangulator`:
    `mvcap.geometry.Triangulator.views_constants`; `projection`: a `CameraStack`'s A01, t01, A2, t2, f2, c2.
    → X (K, 3) mm, the views used (K, C), their reprojection errors (K, C) px (NaN where not used) and the
    covariances (K, 3, 3) mm²."""
    w, thr = weights
    k, n_cam = used.shape
    X, err, cov = np.empty((k, 3)), np.empty((k, n_cam)), np.empty((k, 3, 3))
    out = np.array(used, dtype=np.bool_, order="C")  # the kernel drops views in place
    _k().triangulate_views(
        _own(uv, _F64), out, _own(w, _F64),
        _own(thr, _F64), int(min_keep), triangulator, projection, X, cov, err,
    )  # fmt: skip
    return X, out, err, cov


def views_summary(
    used: BoolArray, err: FloatArray, X: FloatArray, thr: FloatArray, min_views: int
) -> tuple[BoolArray, IntArray, FloatArray, IntArray]:
    """`fusion.nview.views.summarize` of points X (K, 3) mm seen in views `used` (K, C) with errors `err` and
    thresholds `thr` (K, C) px: consistent (K,), views used (K,), RMS error (K,) px, camera bits (K,)."""
    k = used.shape[0]
    ok, n, rms, mask = np.empty(k, np.bool_), np.empty(k, np.int64), np.empty(k), np.empty(k, np.int64)
    _k().views_summary(
        _own(used, _B1), _own(err, _F64),
        _own(X, _F64), _own(thr, _F64), int(min_views),
        ok, n, rms, mask,
    )  # fmt: skip
    return ok, n, rms, mask


def mahalanobis(d: FloatArray, S: FloatArray) -> FloatArray:
    """dᵀ S⁻¹ d (K,) of differences d (K, 3) on invertible covariances S (K, 3, 3) (`mvcap.geometry.mahalanobis`)."""
    out = np.empty(len(d))
    _k().mahalanobis(_own(d, _F64), _own(S, _F64), out)
    return out


class FrameArrays(NamedTuple):
    """`frame_fill`'s result: ideal pixels (C, B, 2), usable, merged and whole (C, B), spread (C, B, 3)."""

    uv: FloatArray
    usable: BoolArray
    merged: BoolArray
    whole: BoolArray
    spread: FloatArray
    any_merged: bool


def frame_fill(
    norm: FloatArray,
    counts: IntArray,
    pinhole: tuple[FloatArray, FloatArray],
    fields: tuple[BoolArray, FloatArray, FloatArray, FloatArray],
    limits: tuple[float, float],
) -> FrameArrays:
    """`fusion.nview.blobs.Frame.build` from the cameras' blobs concatenated: normalised points (M, 2),
    `counts` (C,) per camera, `pinhole` their focal lengths and centres (C, 2) px, `fields` the merged flags,
    roundness, areas px and radii px (M,) each, `limits` the split elongation and minimum area px."""
    n_cam, b_max = counts.size, int(counts.max(initial=0))
    uv, spread = np.empty((n_cam, b_max, 2)), np.empty((n_cam, b_max, 3))
    usable, merged, whole = (np.empty((n_cam, b_max), np.bool_) for _ in range(3))
    any_merged = _k().frame_fill(
        _own(norm, _F64), _own(counts, _I64),
        *(_own(a, _F64) for a in pinhole), _own(fields[0], _B1),
        *(_own(a, _F64) for a in fields[1:]), (float(limits[0]), float(limits[1])),
        uv, usable, merged, whole, spread,
    )  # fmt: skip
    return FrameArrays(uv, usable, merged, whole, spread, bool(any_merged))


def cross_lines(
    o1: FloatArray, d1: FloatArray, o2: FloatArray, d2: FloatArray, min_sin: float
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """`mvcap.geometry.midpoint_two_rays`: origins (3,) or (N, 3) mm, directions (N, 3) → midpoints (N, 3) mm,
    gaps (N,) mm, feet s, t (N,); NaN for rays within asin(`min_sin`) of parallel."""
    n = len(d1)
    points, gap, s, t = np.empty((n, 3)), np.empty(n), np.empty(n), np.empty(n)
    _k().cross_lines(
        _own(o1.reshape(-1, 3), _F64), _own(d1, _F64), _own(o2.reshape(-1, 3), _F64), _own(d2, _F64),
        float(min_sin), points, gap, s, t,
    )  # fmt: skip
    return points, gap, s, t


def pairwise_distance(a: FloatArray, b: FloatArray) -> FloatArray:
    """Euclidean distances (A, B) between the rows of a (A, K) and b (B, K) (`fusion.subsystem.pairwise_distance`)."""
    out = np.empty((len(a), len(b)))
    _k().pairwise_distance(_own(a, _F64), _own(b, _F64), out)
    return out


def ray_pairs(
    centers_mm: FloatArray,
    rays: tuple[IntArray, FloatArray],
    pairs: tuple[IntArray, IntArray] | None,
    limits: tuple[float, float, float],
) -> tuple[FloatArray, FloatArray, IntArray, IntArray]:
    """`fusion.nview.candidates.pair_candidates`' cross lines: `rays` the cameras (G,) and unit directions
    (G, 3) of the free blobs, from the cameras' centres (C, 3) mm; of every pair i < j in different cameras
    (`pairs` None) or of the given pairs (E,) each; `limits` min sin of their angle, max gap mm, min depth mm.
    → the kept pairs' midpoints (M, 3) mm, gaps (M,) mm, and i, j (M,), in pair order."""
    cam_of, d = rays
    per_cam = np.bincount(cam_of)
    n = (cam_of.size**2 - int((per_cam * per_cam).sum())) // 2 if pairs is None else pairs[0].size
    i_in, j_in = (_NO_INDEX, _NO_INDEX) if pairs is None else pairs
    X, gap = np.empty((n, 3)), np.empty(n)
    i_out, j_out = np.empty(n, np.int64), np.empty(n, np.int64)
    m = _k().ray_pairs(
        _own(centers_mm, _F64), _own(cam_of, _I64), _own(d, _F64),
        _own(i_in, _I64), _own(j_in, _I64), pairs is None,
        *(float(v) for v in limits), X, gap, i_out, j_out,
    )  # fmt: skip
    return X[:m], gap[:m], i_out[:m], j_out[:m]


_NO_INDEX = np.zeros(0, np.int64)


# -- gating and assignment -----------------------------------------------------------------------------------
def project_gate(
    X: FloatArray, P: FloatArray, stack: tuple[FloatArray, ...]
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Points X (T, 3) mm with position covariances P (T, 3, 3) into the cameras of `stack` (a `CameraStack`'s
    A01, R2, A2, t01, t2, f2, c2): ideal pixels (T, C, 2), Jᵀ (T, 3, 2C), depths (T, C) mm and P Jᵀ (T, 3, 2C),
    as `CameraStack.project_kc(X, jacobian=True)` and `P @ Jᵀ` give them."""
    n_t, n_cam = len(X), stack[2].shape[1]
    uv, z = np.empty((n_t, n_cam, 2)), np.empty((n_t, n_cam))
    JT, MT = np.empty((n_t, 3, 2 * n_cam)), np.empty((n_t, 3, 2 * n_cam))
    _k().project_gate(
        _own(X, _F64), _own(P, _F64),
        *(_own(a, _F64) for a in stack), uv, JT, z, MT,
    )  # fmt: skip
    return uv, JT, z, MT


class GatedEdges(NamedTuple):
    """`gate_assign`'s result: the gated (marker row, camera, blob) edges (E,) each and their costs
    d² + log det S (E,), in (row, camera, blob) order; the assignment (T, C) (-1 = none) of every camera the
    kernel settled; and `left`, the edges (indices) of the cameras left for the Hungarian method."""

    rows: IntArray
    cams: IntArray
    cols: IntArray
    costs: FloatArray
    assign: IntArray
    left: IntArray


def gate_assign(
    uv: FloatArray,
    pred: FloatArray,
    MT: FloatArray,
    JT: FloatArray,
    z: FloatArray,
    var: float,
    gate_chi2: float,
    max_gate_px: float,
    min_depth_mm: float,
) -> GatedEdges:
    """Steps 2–3 of `nview` (`fusion.nview.mode._assign_2d` and `gating.assign_sparse`): gate blobs uv (C, B, 2)
    px to the predictions pred (T, C, 2) px by S = J P Jᵀ + var·I (MT = P Jᵀ and JT = Jᵀ (T, 3, 2C), z (T, C)
    depths mm): |r|² ≤ min(chi2·λmax(S), max_gate_px²) in front of the camera, then d² = rᵀ S⁻¹ r ≤ chi2;
    and assign per camera the edges without conflict, or whose conflict is one marker or one blob."""
    n_t, n_cam = z.shape
    rows, cams, cols, costs = _k().gate_edges(
        np.ascontiguousarray(uv, dtype=np.float64),
        np.ascontiguousarray(pred, dtype=np.float64),
        np.ascontiguousarray(MT, dtype=np.float64),
        np.ascontiguousarray(JT, dtype=np.float64),
        np.ascontiguousarray(z, dtype=np.float64),
        float(var),
        float(gate_chi2),
        float(max_gate_px) ** 2,
        float(min_depth_mm),
    )
    assign = np.empty((n_t, n_cam), np.int64)
    left = _k().assign_edges(rows, cams, cols, costs, n_cam, n_t, uv.shape[1], assign)
    return GatedEdges(rows, cams, cols, costs, assign, left)


# -- re-identification ----------------------------------------------------------------------------------------
def follow_anchors(
    lost: IntArray,
    snaps: tuple[IntArray, BoolArray, FloatArray],
    measured: BoolArray,
    last_p: FloatArray,
    x: FloatArray,
    pairs: tuple[IntArray, FloatArray, FloatArray, FloatArray],
    limits: tuple[int, float, float, float],
) -> None:
    """`fusion.nview.reid.ReIdentification._follow_anchors`' carry of the lost markers `lost` (L,) by their
    anchors: `snaps` each marker's snapshot (n,), the snapshots' measured masks (R, n) and positions (R, n, 3);
    `last_p` (n, 3) where each was last measured; `x` (n, 6) the states, updated in place; `pairs` the packed
    pair index (n, n) and distance statistics (count, M2, mean); `limits` the anchors, the frames a pair needs,
    the rigid σ and the longest rigid pair (mm, 0 = none)."""
    snap_of, snap_ok, snap_p = snaps
    pidx, pair_n, pair_m2, pair_mean = pairs
    k, min_frames, rigid_std_mm, rigid_max_mm = limits
    _kp().follow_anchors(
        np.ascontiguousarray(lost, dtype=np.int64), snap_of, snap_ok, snap_p, measured, last_p, x, pidx, pair_n,
        pair_m2, pair_mean, int(k), float(min_frames), float(rigid_std_mm), float(rigid_max_mm),
    )  # fmt: skip


def pair_stats(
    x: FloatArray, measured_rows: IntArray, pairs: tuple[IntArray, FloatArray, FloatArray, FloatArray]
) -> None:
    """`fusion.nview.reid.ReIdentification._pair_stats`: Welford's update, in place, of the distance statistics
    (`pairs`: the packed pair index (n, n), count, M2, mean) of every pair of the markers `measured_rows` (K,),
    ascending, at their positions x (n, ≥ 3) mm; the same arithmetic, the same bits."""
    pidx, pair_n, pair_m2, pair_mean = pairs
    _kp().pair_stats(x, np.ascontiguousarray(measured_rows, dtype=np.int64), pidx, pair_n, pair_mean, pair_m2)


def rigid_cost(
    slots: IntArray,
    X: FloatArray,
    paired: bool,
    state: tuple[FloatArray, BoolArray, IntArray, int],
    pairs: tuple[IntArray, FloatArray, FloatArray, FloatArray],
    limits: tuple[float, float, float, float, float, float, int],
) -> tuple[FloatArray, IntArray, BoolArray]:
    """`fusion.nview.reid.ReIdentification._rigid_cost` (n ≤ 128 markers: its sums in NumPy's order, the same
    bits): `state` the positions x (n, ≥ 3), alive (n,), frames since measured (n,) and the `since` partners
    count at; `pairs` the packed pair index (n, n) and distance statistics (count, M2, mean); `limits` frames a
    pair needs, rigid σ, longest rigid pair (0 = none), floor², z² cap, missing partner's cost, anchors.
    → cost (S, K), partners (S,), test (S, K) (K = 1 when `paired`)."""
    x, alive, since_now, since = state
    pidx, pair_n, pair_m2, pair_mean = pairs
    n_s, n_k = slots.size, 1 if paired else X.shape[0]
    cost, n_rig, ok = np.empty((n_s, n_k)), np.empty(n_s, np.int64), np.empty((n_s, n_k), np.bool_)
    lim = (*(float(v) for v in limits[:6]), int(limits[6]))
    _kp().rigid_cost(
        np.ascontiguousarray(slots, dtype=np.int64), np.ascontiguousarray(X, dtype=np.float64), bool(paired), x,
        alive, since_now, int(since), pidx, pair_n, pair_m2, pair_mean, lim, cost, n_rig, ok,
    )  # fmt: skip
    return cost, n_rig, ok


def double_blobs(
    uv: FloatArray,
    spread: FloatArray,
    assign: IntArray,
    predicted: tuple[FloatArray, FloatArray],
    limits: tuple[float, float, float],
) -> BoolArray | None:
    """`fusion.nview.mode.NViewFusion._double_blobs`: the views (T, C) of blobs uv (C, B, 2) (second moments
    `spread` (C, B, 3)) taken by `assign` (T, C) that hold a second tracked marker; `predicted` the markers'
    projections (T, C, 2) px and depths (T, C) mm; `limits` the gate (px²), 4·share² and the least depth (mm).
    None where no view is such."""
    pred, z = predicted
    lim_sq, share_sq4, min_depth = limits
    double = np.zeros(assign.shape, np.bool_)
    found = _k().double_blobs(
        uv, spread, np.ascontiguousarray(assign, dtype=np.int64), pred, z, float(lim_sq), float(share_sq4),
        float(min_depth), double,
    )  # fmt: skip
    return double if found else None


def share_merged(
    views: tuple[IntArray, FloatArray],
    pred_px: FloatArray,
    frame: tuple[BoolArray, FloatArray, FloatArray],
    few: BoolArray,
    lim: float,
    flags: tuple[IntArray, BoolArray],
) -> None:
    """`fusion.nview.mode.NViewFusion._share_merged` in place on `views` assign (T, C) and uv (T, C, 2) and on
    `flags`' uncertain (n,) (the tracked markers' slots (T,) first): `pred_px` their predictions (T, C, 2),
    `frame` the blobs' merged flags (C, B), centroids (C, B, 2) px and disc moments (C, B, 3) px², `few` (T,)
    the markers short of views, `lim` the d² bound."""
    assign, uv = views
    merged, centroid, spread = frame
    tracked, uncertain = flags
    _k().share_merged(
        assign, uv, _own(pred_px, _F64), _own(merged, _B1),
        _own(centroid, _F64), _own(spread, _F64),
        _own(few, _B1), float(lim), _own(tracked, _I64),
        uncertain,
    )  # fmt: skip


def sigma_sums(
    used: BoolArray, err: FloatArray, w: FloatArray, ok: BoolArray, w_min: float | None
) -> tuple[int, float]:
    """`fusion.nview.noise.BlobNoise._adapt_sigma`'s degrees of freedom and Σ r² (px²) over the points `ok`
    (K,) of views `used` (K, C) with errors `err` px and weights `w` (K, C); with `w_min`, only points whose
    used views all weigh ≥ it."""
    dof, sq = _k().sigma_sums(
        _own(used, _B1), _own(err, _F64),
        _own(w, _F64), _own(ok, _B1), w_min is not None,
        float(w_min or 0.0),
    )  # fmt: skip
    return int(dof), float(sq)


def one_view_update(
    state: tuple[FloatArray, FloatArray],
    frame: tuple[FloatArray, BoolArray],
    predicted: tuple[FloatArray, FloatArray],
    views: tuple[IntArray, IntArray, IntArray, IntArray],
    limits: tuple[float, float, float, float],
) -> int:
    """`fusion.nview.mode.NViewFusion._one_view` in place on `state` x (n, 6), P (n, 6, 6): `frame` the blobs
    uv (C, B, 2) px and their merged flags (C, B); `predicted` the tracked markers' projections (T, C, 2) and
    Jacobians Jᵀ (T, 3, 2C); `views` the rows (M,) of those with one blob, `tracked` (T,) their slots, and
    each one's camera and blob (M,); `limits` the pixel variance, the d² gate, the clearance factor and its
    floor (px). Returns how many were corrected."""
    x, P = state
    xc, Pc = np.ascontiguousarray(x, dtype=np.float64), np.ascontiguousarray(P, dtype=np.float64)
    uv, merged = frame
    rows, tracked, cam, blob = (np.ascontiguousarray(v, dtype=np.int64) for v in views)
    count = int(
        _k().one_view_update(
            xc, Pc, np.ascontiguousarray(uv, dtype=np.float64), np.ascontiguousarray(merged, dtype=np.bool_),
            np.ascontiguousarray(predicted[0], dtype=np.float64), np.ascontiguousarray(predicted[1], dtype=np.float64),
            rows, tracked, cam, blob, *(float(v) for v in limits),
        )
    )  # fmt: skip
    if xc is not x:
        x[...] = xc
    if Pc is not P:
        P[...] = Pc
    return count


# -- nview's Kalman filter -----------------------------------------------------------------------------------
def kf_predict(
    state: tuple[FloatArray, FloatArray],
    alive: BoolArray,
    model: tuple[FloatArray, FloatArray],
    accel_mm_s2: FloatArray,
    scale: tuple[float, float],
) -> None:
    """`fusion.nview.filter.KalmanSteps._predict`'s x ← F x, P ← F P Fᵀ + s Q in place on `state` x (n, 6),
    P (n, 6, 6) for the `alive` (n,) markers; `model` F and Q (6, 6); s each marker's `_accel_scale` from its
    smoothed acceleration (n, 3) mm/s² and `scale` = (σ mm/s², the bound on |a| / σ)."""
    x, P = state
    F, Q = model
    _k().kf_predict(
        x, P, _own(alive, _B1), F, Q, _own(accel_mm_s2, _F64),
        float(scale[0]), float(scale[1]),
    )  # fmt: skip


def kf_update(
    state: tuple[FloatArray, FloatArray, FloatArray],
    since: IntArray,
    measurement: tuple[IntArray, FloatArray, FloatArray],
    dt_s: float,
) -> None:
    """`fusion.nview.filter.KalmanSteps._update` in place on `state` x (n, 6), P (n, 6, 6), the smoothed
    acceleration (n, 3): `measurement` the markers idx (K,), points z (K, 3) mm and covariances R (K, 3, 3);
    `since` (n,) frames since each was last measured, `dt_s` one frame."""
    x, P, accel = state
    idx, z, R = measurement
    _k().kf_update(
        x, P, accel, _own(since, _I64), _own(idx, _I64),
        _own(z, _F64), _own(R, _F64), float(dt_s),
    )  # fmt: skip


# -- the α-β filter ------------------------------------------------------------------------------------------
def ab_predict(
    state: tuple[FloatArray, ...], dt_s: float, use_acceleration: bool
) -> tuple[FloatArray, FloatArray]:
    """Eqs. (2), (3): new p̂, Δp̂ (n, 3) from `state` p, v̂, â, Δp, Δv, Δa (n, 3) each."""
    p = state[0]
    p_hat, dp_hat = np.empty_like(p), np.empty_like(p)
    _k().ab_predict(*state, float(dt_s), bool(use_acceleration), p_hat, dp_hat)
    return p_hat, dp_hat


def ab_update(
    measured_mm: FloatArray,
    is_measured: BoolArray,
    target_mm_s: FloatArray,
    gains: tuple[float, float, float, float, float],
    state: tuple[FloatArray, ...],
    counters: tuple[IntArray, IntArray],
) -> None:
    """Eqs. (3)–(7) in place: `gains` α, β, Δt s, v̂ decay, â decay; `state` p, p̂, Δp, Δp̂, v, v̂, Δv, a, â,
    Δa, p_last (n, 3) each; `counters` frames since the last measurement and measurements (n,) each."""
    _k().ab_update(
        np.ascontiguousarray(measured_mm, dtype=np.float64),
        np.ascontiguousarray(is_measured, dtype=np.bool_),
        np.ascontiguousarray(target_mm_s, dtype=np.float64),
        *(float(g) for g in gains),
        *state,
        *counters,
    )


# -- rigid bodies ------------------------------------------------------------------------------------------
class RigidGate(NamedTuple):
    """`rigid_gate`'s result, per body (B,): `good` (every marker's nearest point inside the gate, RMS within
    the bound), `nearest` (B, Kmax) point rows, the fit `r` (B, 3, 3), `t` (B, 3) mm and `rms_mm` (B,), and the
    prediction `p_pred` (B, 3) mm, `r_pred` (B, 3, 3)."""

    good: BoolArray
    nearest: IntArray
    r: FloatArray
    t: FloatArray
    rms_mm: FloatArray
    p_pred: FloatArray
    r_pred: FloatArray


def rigid_gate(
    points_mm: FloatArray,
    bodies: tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray],
    state: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    dt_s: FloatArray,
    gate_mm: FloatArray,
    fast_rms_mm: float,
) -> RigidGate:
    """Step 1 of `fusion.rigid` for every tracked body at once (`RigidBodyTracker._batch_gated`): points (N, 3)
    mm; `bodies` far (B, Kmax, 3), centred (B, Kmax, 3), centroid (B, 3), centred_sq (B,), count (B,) (the
    padded definitions); `state` p (B, 3), R (B, 3, 3), v (B, 3), ω (B, 3) of the tracks; dt_s (B,), gate_mm
    (B,)."""
    far, centred, centroid, centred_sq, count = bodies
    p, r, v, w = state
    out = _kp().rigid_gate(
        np.ascontiguousarray(points_mm, dtype=np.float64), far, centred, centroid, centred_sq, count,
        p, r, v, w, dt_s, gate_mm, float(fast_rms_mm),
    )  # fmt: skip
    return RigidGate(*out)


def rigid_correct(
    measured: tuple[FloatArray, FloatArray],
    predicted: tuple[FloatArray, FloatArray],
    speed: tuple[FloatArray, FloatArray],
    dt_s: FloatArray,
    gains: tuple[FloatArray, FloatArray, FloatArray],
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """`fusion.rigid._Track.correct` and `quat_from_matrix` for bodies (B,): `measured` and `predicted` poses
    p (B, 3) mm, R (B, 3, 3); `speed` v (B, 3) mm/s, ω (B, 3) rad/s, updated in place; dt_s (B,); `gains` α, β,
    α_rotation (B,) each. Returns the filter's p (B, 3), R (B, 3, 3) and R's quaternion (x, y, z, w) (B, 4)."""
    n = dt_s.shape[0]
    p_out, r_out, q_out = np.empty((n, 3)), np.empty((n, 3, 3)), np.empty((n, 4))
    _kp().rigid_correct(*measured, *predicted, *speed, dt_s, *gains, p_out, r_out, q_out)
    return p_out, r_out, q_out


class RigidTracked(NamedTuple):
    """`rigid_track`'s result, per body (B,): the fit's position `t_mm` (B, 3), the filter's rotation
    `q_xyzw` (B, 4), velocities `v_mm_s`, `w_rad_s` (B, 3), `rms_mm` (B,) and the fused `marker_ids` (B, Kmax)
    used (-1 past a body's markers)."""

    t_mm: FloatArray
    q_xyzw: FloatArray
    v_mm_s: FloatArray
    w_rad_s: FloatArray
    rms_mm: FloatArray
    marker_ids: IntArray


def _own(a: NDArray[Any], dtype: np.dtype[Any]) -> NDArray[Any]:
    """`a` as the C-contiguous, writable array of `dtype` the kernels were loaded with (a copy only if not:
    another layout would compile another specialisation in the live path)."""
    if a.dtype is dtype:
        flags = a.flags
        if flags.c_contiguous and flags.writeable:
            return a
    return np.array(a, dtype=dtype, order="C")


_F64, _I64, _I8, _B1 = np.dtype(np.float64), np.dtype(np.int64), np.dtype(np.int8), np.dtype(np.bool_)


def rigid_track(
    fused: tuple[FloatArray, NDArray[np.int8], FloatArray, IntArray],
    bodies: tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray],
    state: tuple[FloatArray, FloatArray, FloatArray, FloatArray, IntArray],
    clock: tuple[int, int, int],
    params: FloatArray,
) -> RigidTracked | None:
    """`fusion.rigid.RigidBodyTracker.step`'s usual frame set in one call: every body tracked and found in its
    gate on points of its own, each fit clean; then the weighted refit and the SE(3) filter's correction, the
    `state` updated in place. None (the state untouched) when the frame set needs the body-by-body way.
    `fused` p (N, 3) mm, class (N,), residual px (N,) (or (0,)), IDs (N,); `bodies` `rigid_gate`'s; `state`
    p (B, 3), R (B, 3, 3), v (B, 3), ω (B, 3), and (B, 5) alive, coast, updates, t_ns, frame of the last fit;
    `clock` t_ns, frame index, predicted class; `params` (10,) (`mvcap.kernels._numba_post.rigid_track`)."""
    p, cls, res, ids = fused
    far = bodies[0]
    n_b, k_max = far.shape[0], far.shape[1]
    out = (np.empty((n_b, 3)), np.empty((n_b, 4)), np.empty((n_b, 3)), np.empty((n_b, 3)), np.empty(n_b),
           np.empty((n_b, k_max), np.int64))  # fmt: skip
    ok = _kp().rigid_track(
        _own(p, _F64), _own(cls, _I8), _own(res, _F64), _own(ids, _I64), *bodies, *state,
        *clock, params, *out,
    )  # fmt: skip
    return RigidTracked(*out) if ok else None


# -- labelling ---------------------------------------------------------------------------------------------
def label_check(
    where_mm: FloatArray,
    edges: tuple[IntArray, IntArray, BoolArray, FloatArray, FloatArray],
    strikes: IntArray,
    min_bad_soft: int,
) -> IntArray:
    """`fusion.labeling.Labeller._check`'s counts and strikes: labelled positions `where_mm` (M, 3) (NaN none);
    `edges` a, b (E,), inside a segment (E,), expected distance and gate (E,) mm; `strikes` (M,) updated in
    place (a suspect marker's grow by one, others go to 0). Returns each marker's segment pairs broken (M,)."""
    a, b, hard, expect, gate = edges
    h_bad: IntArray = _kp().label_check(where_mm, a, b, hard, expect, gate, strikes, int(min_bad_soft))
    return h_bad


def pair_costs(
    a: int, cand: IntArray, where_mm: FloatArray, tables: tuple[FloatArray, FloatArray, BoolArray]
) -> tuple[FloatArray, FloatArray]:
    """`fusion.labeling.Labeller._pair_costs`: the costs (n,) of tracks a and b, b in `cand` (n,), as labelled
    and swapped; `tables` the expected distances, tolerances and rigid mask (M, M)."""
    expect, tol, rigid = tables
    now, swapped = _kp().pair_costs(
        int(a), np.ascontiguousarray(cand, dtype=np.int64), where_mm, expect, tol, rigid
    )
    return now, swapped


def label_tables(
    seg_scale: FloatArray,
    seg_of: IntArray,
    rel: tuple[float, bool, float, float],
    pair_tables: tuple[FloatArray, BoolArray, FloatArray, FloatArray],
    edges: tuple[IntArray, IntArray],
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """`fusion.labeling.Labeller._refresh`: the expected distances and tolerances (M, M) of every pair for the
    segment scales `seg_scale` (S,; NaN unknown) of the markers' segments `seg_of` (M,; -1 none), and the
    expected distance and gate of each edge a–b (E,). `rel` the config's `tol_rel`, `tol_scales`, `tol_mm`,
    `unknown_scale_rel`; `pair_tables` the learned distances, the segment mask, the spread term and the
    stable pairs' extra tolerance (M, M). New arrays every call (a rival labeller shares the old ones)."""
    d_mm, hard, sd_term, soft_rel = pair_tables
    m, n_e = seg_of.shape[0], edges[0].shape[0]
    out = (np.empty((m, m)), np.empty((m, m)), np.empty(n_e), np.empty(n_e))
    params = np.array([rel[0], 1.0 if rel[1] else 0.0, rel[2], rel[3]])
    _kp().label_tables(seg_scale, seg_of, params, d_mm, hard, sd_term, soft_rel, edges[0], edges[1], out)
    return out


def label_scales(
    where_mm: FloatArray,
    pairs: tuple[IntArray, IntArray],
    tables: tuple[FloatArray, FloatArray, FloatArray],
    seg_of: IntArray,
    seg_scale: FloatArray,
) -> None:
    """`fusion.labeling.Labeller._update_scales`' smoothing of `seg_scale` (S,), in place, from the segments'
    pairs a–b (P,) between the labelled `where_mm` (M, 3); `tables` the expected distances, tolerances and
    learned distances (M, M)."""
    expect, tol, d_mm = tables
    _kp().label_scales(where_mm, pairs[0], pairs[1], expect, tol, d_mm, seg_of, seg_scale)


def label_predict(
    template_mm: FloatArray,
    base: IntArray,
    q_mm: FloatArray,
    triples: IntArray,
    gates: tuple[float, float],
) -> tuple[IntArray, FloatArray, BoolArray]:
    """`fusion.labeling._predict`: a segment's placements from its base triangle's matches `triples` (T, 3) on
    the tracks `q_mm` (U, 3): the track rows of its k markers (T, k; -1 none), the scales (T,) and where a track
    lies within twice the gate (T, k); `gates` the prediction's gate (mm at scale 1) and the ambiguity share.
    The rotations by the kernels' Jacobi SVD: LAPACK's to rounding."""
    k, n_t = template_mm.shape[0], triples.shape[0]
    mapping, scale, close = np.empty((n_t, k), np.int64), np.empty(n_t), np.empty((n_t, k), np.bool_)
    _kp().label_predict(
        _own(template_mm, _F64), _own(base, _I64), _own(q_mm, _F64), _own(triples, _I64),
        float(gates[0]), float(gates[1]), mapping, scale, close,
    )  # fmt: skip
    return mapping, scale, close


def label_swaps(
    where_mm: FloatArray,
    bad: IntArray,
    near: BoolArray,
    tables: tuple[FloatArray, FloatArray, BoolArray],
    gain_ratio: tuple[float, float],
) -> list[tuple[int, int]]:
    """`fusion.labeling.Labeller._swap`'s loop: the exchanges (a, b), in order, of labelled markers whose tracks
    fit far better swapped (`where_mm` (M, 3) is left as it is: the caller exchanges its rows), `bad` (n,) the
    markers breaking a segment pair, `near` (M, M) the markers each may be exchanged with; `tables` the
    expected distances, tolerances and rigid mask (M, M); `gain_ratio` the `swap_gain` and `swap_ratio`."""
    expect, tol, rigid = tables
    pairs = np.empty((where_mm.shape[0], 2), dtype=np.int64)
    n = _kp().label_swaps(
        _own(where_mm, _F64), np.ascontiguousarray(bad, dtype=np.int64), near, expect, tol, rigid,
        float(gain_ratio[0]), float(gain_ratio[1]), pairs,
    )  # fmt: skip
    return [(int(a), int(b)) for a, b in pairs[:n].tolist()]


def turn_costs(
    where_mm: FloatArray,
    symmetry: tuple[IntArray, IntArray, IntArray, BoolArray],
    tables: tuple[FloatArray, FloatArray],
) -> tuple[float, float]:
    """`fusion.labeling.Labeller._turn_costs`: a segment's stable pairs across as labelled and permuted;
    `symmetry` its markers (k,), them as labelled then permuted (2k,), the markers of other segments (P,) and
    the stable-pair mask (2k, P) (k·P ≤ 128); `tables` the expected distances and tolerances (M, M)."""
    idx, both, near, soft = symmetry
    expect, tol = tables
    out = _kp().turn_costs(where_mm, idx, both, near, soft, expect, tol, np.empty(idx.size * near.size))
    return float(out[0]), float(out[1])


# -- start-up ------------------------------------------------------------------------------------------------
def warm_up_in_background(name: str = "mvcap-kernels-warm-up") -> threading.Thread | None:
    """`warm_up` on a daemon thread, so that a service starts at once on the reference and switches to the
    kernels when they are loaded. Once per process: None if it runs or ran already, or with NumPy."""
    global _warm_thread  # noqa: PLW0603  (one warm-up per process)
    if _warm or _warm_thread is not None or _backend != "numba":  # the per-frame-set call's fast path
        return None
    with _warm_lock:
        if _backend != "numba" or _warm or _warm_thread is not None:
            return None
        _warm_thread = threading.Thread(target=warm_up, name=name, daemon=True)
        _warm_thread.start()
        return _warm_thread


def warm_up(capture_only: bool = False) -> float:
    """Load (or compile, on a fresh machine) every kernel with the argument types the live path passes, then
    switch the callers to them (`active`), so that no JIT compilation ever happens later. Returns the seconds
    it took; 0 with the NumPy backend. A kernel that cannot load (no writable cache, a numba error) is logged
    and this process stays on the NumPy reference: same results, slower.

    `capture_only` (a capture node, which detects and draws mock frames and fuses nothing): load those kernels
    only, when the cache holds every kernel (`is_cached`), so that any other one a node calls is a cache hit
    on its first call, never a compile; with no usable cache every kernel is compiled as without it."""
    global _warm, _backend  # noqa: PLW0603  (the process-wide switch `active` reads)
    if _backend != "numba":
        return 0.0
    t0 = time.monotonic_ns()
    with _warm_lock:
        if not _warm:
            try:
                if capture_only and is_cached():
                    _load_capture_kernels()
                else:
                    _load_every_kernel()
            except Exception as err:  # any numba failure: the reference is always there
                log.warning(
                    "compiled kernels unavailable (%s: %s); the NumPy reference runs", type(err).__name__, err
                )
                _backend = "numpy"
                return 0.0
            _warm = True
            with contextlib.suppress(OSError):  # a read-only cache: later starts compile in the background
                if not is_cached():
                    _stamp_file().write_text(_stamp())
    return (time.monotonic_ns() - t0) / 1e9


def _stamp() -> str:
    """What the cache was compiled from: this source, numba's version and Python's (numba's own index says the
    same per kernel, but only once numba has been imported and the kernel loaded)."""
    import hashlib
    from importlib.metadata import version

    sources = b"".join(Path(__file__).with_name(f).read_bytes() for f in ("_numba.py", "_numba_post.py"))
    digest = hashlib.sha256(sources).hexdigest()[:16]
    return f"{digest} numba {version('numba')} python {sys.version_info[0]}.{sys.version_info[1]}"


def _stamp_file() -> Path:
    return cache_dir() / "mvcap-kernels.stamp"


def is_cached() -> bool:
    """True when `cache_dir()` holds every kernel compiled from the present source (`warm_up` wrote its stamp)
    and numba can use it (it needs to write there): loading then takes about a second, compiling a minute."""
    try:
        return os.access(cache_dir(), os.W_OK) and _stamp_file().read_text() == _stamp()
    except OSError:
        return False


def warm_up_before_live(capture_only: bool = False) -> None:
    """The live path's start (a capture node, the fusion thread), before frames flow: load cached kernels now
    (a capture node its own, `warm_up`'s `capture_only`); with no usable cache, compile every kernel on a
    background thread instead and run the reference meanwhile, so that a minute of compiling never holds up
    capture or the watchdog (`./dev` fills the cache at install)."""
    if _backend != "numba" or _warm:
        return
    if is_cached():
        warm_up(capture_only)
        return
    log.warning(
        "compiled kernels not in the cache %s: compiling in the background; the NumPy reference runs until then",
        cache_dir(),
    )
    warm_up_in_background()


def draw_stamps(
    img: NDArray[np.uint8],
    bank: tuple[NDArray[np.uint8], IntArray, IntArray],
    q: IntArray,
    xi: IntArray,
    yi: IntArray,
    ix: IntArray,
    iy: IntArray,
    sub: int,
) -> None:
    """Max-blend blob stamps into `img` in place: `bank` = (flat stamps, offset and size per diameter bucket),
    per blob its bucket q, centre pixel (xi, yi) and sub-pixel offset (ix, iy) of `sub` (`drivers.mock`)."""
    _k().draw_stamps(img, *bank, q, xi, yi, ix, iy, int(sub))


def _load_nview_kernels(consts: tuple[FloatArray, FloatArray, FloatArray, FloatArray]) -> None:
    """`nview`'s per-frame-set kernels and the geometry's (`_load_every_kernel`'s share), on tiny inputs of
    the live path's argument types; `consts` a triangulator's constants as `triangulate` takes them."""
    views = (*consts, np.zeros((2, 2)), 0.0, 1.0, np.zeros(3))
    ones2 = np.ones((1, 2))
    projection = (np.ones((3, 4)), np.ones(4), np.ones((3, 2)), np.ones(2), np.ones(4), np.ones(4))
    triangulate_views(np.ones((1, 2, 2)), np.ones((1, 2), np.bool_), (ones2, ones2), 2, views, projection)
    views_summary(np.ones((1, 2), np.bool_), ones2, np.ones((1, 3)), ones2, 2)
    mahalanobis(np.ones((1, 3)), np.eye(3)[None].copy())
    for origin in (np.zeros(3), np.zeros((2, 3))):
        cross_lines(origin, np.eye(3)[:2].copy(), origin + 1.0, np.eye(3)[1:].copy(), 1e-6)
    for k in (2, 3):
        pairwise_distance(np.ones((2, k)), np.zeros((3, k)))
    frame_fill(np.ones((2, 2)), np.array([1, 1]), (np.ones((2, 2)), np.ones((2, 2))),
               (np.zeros(2, np.bool_), np.ones(2), np.ones(2), np.ones(2)), (1.5, 4.0))  # fmt: skip
    rays = (np.arange(2, dtype=np.int64), np.eye(3)[:2].copy())
    for pairs in (None, (np.zeros(1, np.int64), np.ones(1, np.int64))):
        ray_pairs(np.eye(3), rays, pairs, (1e-3, 10.0, 0.0))
    project_gate(np.ones((2, 3)), np.ones((2, 3, 3)), (np.ones((3, 2)), np.ones((3, 2)), np.ones((3, 1)),
                 *(np.ones(n) for n in (2, 1, 2, 2))))  # fmt: skip
    share_merged((np.array([[0, -1], [-1, 0]]), np.ones((2, 2, 2))), np.ones((2, 2, 2)),
                 (np.ones((2, 1), np.bool_), np.ones((2, 1, 2)), np.ones((2, 1, 3))), np.ones(2, np.bool_), 4.0,
                 (np.arange(2), np.zeros(2, np.bool_)))  # fmt: skip
    for w_min in (None, 1.0):
        sigma_sums(np.ones((1, 2), np.bool_), np.ones((1, 2)), np.ones((1, 2)), np.ones(1, np.bool_), w_min)
    x6, p6, eye6 = np.zeros((2, 6)), np.tile(np.eye(6), (2, 1, 1)), np.eye(6)
    kf_predict((x6, p6), np.ones(2, np.bool_), (eye6, eye6), np.zeros((2, 3)), (1.0, 2.0))
    kf_update((x6, p6, np.zeros((2, 3))), np.zeros(2, np.int64), (np.zeros(1, np.int64), np.zeros((1, 3)),
              np.tile(np.eye(3), (1, 1, 1))), 0.01)  # fmt: skip


def _load_every_kernel() -> None:
    _load_capture_kernels()
    _load_fusion_kernels()


def _load_capture_kernels() -> None:
    """A capture node's kernels: detection, and the mock camera's stamps."""
    for width in (32, 36):  # a width of 8k px (scanned 8 px a word) and one not (byte by byte)
        img = np.zeros((32, width), np.uint8)
        img[10:13, 10:13] = 200
        img[20:30, 2:5] = 200
        detect_frame(img, 60, None, None, 2.5, 2, (4.0, 400.0), (3.0, 1.5, 1.8, 2.8))
        img.flags.writeable = False  # frames in shared memory or from a replay are read-only: their own type
        detect_frame(img, 60, 10.0, 2.0, 2.5, 2, (4.0, 400.0), (3.0, 1.5, 1.8, 2.8))
    one = np.ones(1, np.int64)
    draw_stamps(np.zeros((4, 4), np.uint8), (np.ones(4, np.uint8), one * 0, one * 2), one * 0, one, one, one * 0,
                one * 0, 1)  # fmt: skip


def _load_fusion_kernels() -> None:
    """Every kernel but a capture node's: undistortion, triangulation, the fusion modes', the post stages'."""
    xy = np.zeros(2)
    cam = np.zeros(2, np.int64)
    for general in (False, True):
        undistort(xy, xy, cam, np.zeros((1, 8)), general, 1)
    consts = (np.zeros((10, 10)), np.zeros((6, 10)), np.zeros((3, 8)), np.zeros((6, 4)))
    coef = np.zeros((5, 2, 1))
    for refine, w in ((False, None), (True, None), (True, np.zeros((1, 2)))):
        triangulate(consts, coef, (1.0, np.zeros(3)), refine, w, 0.0)
    _load_nview_kernels(consts)
    uv = np.array([[[1.0, 1.0], [1.2, 1.0], [np.nan, np.nan]]])  # (1, 3, 2): a conflict, a NaN blob
    JT = np.ones((2, 3, 2))
    gate_assign(uv, np.ones((2, 1, 2)), JT, JT, np.full((2, 1), 10.0), 1.0, 9.0, 5.0, 1.0)
    pidx = np.array([[6, 0, 1, 2], [0, 6, 3, 4], [1, 3, 6, 5], [2, 4, 5, 6]], dtype=np.int64)
    pidx.flags.writeable = False  # as `fusion.nview.common.pair_index` hands it over
    stats = (pidx, np.full(7, 30.0), np.ones(7), np.ones(7))
    snaps = (np.zeros(4, np.int64), np.ones((1, 4), np.bool_), np.eye(4, 3)[None] * 300.0)
    follow_anchors(np.zeros(1, np.int64), snaps, np.ones(4, np.bool_), np.zeros((4, 3)), np.zeros((4, 6)), stats,
                   (3, 20, 12.0, 0.0))  # fmt: skip
    pair_stats(np.zeros((4, 6)), np.arange(4), (pidx, np.zeros(7), np.zeros(7), np.zeros(7)))
    for paired in (False, True):
        rigid_cost(np.arange(2), np.ones((2, 3)), paired, (np.zeros((4, 6)), np.ones(4, np.bool_),
                   np.zeros(4, np.int64), 0), stats, (20, 12.0, 0.0, 1.0, 25.0, 4.0, 3))  # fmt: skip
    double_blobs(np.ones((2, 1, 2)), np.ones((2, 1, 3)), np.array([[0, -1]]), (np.ones((1, 2, 2)), np.ones((1, 2))),
                 (4.0, 4.0, 0.0))  # fmt: skip
    one_view_update((np.zeros((2, 6)), np.tile(np.eye(6), (2, 1, 1))), (np.ones((2, 1, 2)), np.zeros((2, 1), np.bool_)),
                    (np.zeros((2, 2, 2)), np.ones((2, 3, 4))), (np.zeros(1, np.int64), np.arange(2), np.zeros(1, np.int64),
                    np.zeros(1, np.int64)), (1.0, 9.0, 3.0, 3.0))  # fmt: skip
    z = np.zeros((1, 3))
    state = tuple(z.copy() for _ in range(6))
    ab_predict(state, 0.01, True)
    counters = (np.zeros(1, np.int64), np.zeros(1, np.int64))
    ab_update(
        z,
        np.ones(1, np.bool_),
        np.zeros(3),
        (0.5, 0.5, 0.01, 1.0, 1.0),
        tuple(z.copy() for _ in range(11)),
        counters,
    )
    body = (np.ones((1, 3, 3)), np.zeros((1, 3, 3)), np.zeros((1, 3)), np.zeros(1), np.full(1, 3, np.int64))
    track = (np.zeros((1, 3)), np.eye(3)[None].copy(), np.zeros((1, 3)), np.zeros((1, 3)))
    rigid_gate(np.ones((3, 3)), body, track, np.zeros(1), np.ones(1), 0.5)
    ones = np.ones(1)
    rigid_correct(track[:2], track[:2], (np.zeros((1, 3)), np.zeros((1, 3))), ones, (ones, ones, ones))
    fused = (np.ones((3, 3)), np.ones(3, np.int8), np.ones(3), np.arange(3, dtype=np.int64))
    no_weights = (*fused[:2], np.zeros(0), fused[3])
    params = np.array([120.0, 10.0, 5.0, 60.0, 0.5, 0.8, 0.3, 0.85, 0.0025, 2.0])
    for f in (fused, no_weights):
        p, r, v, w = (a.copy() for a in track)
        rigid_track(f, body, (p, r, v, w, np.array([[1, 0, 1, 0, 0]], np.int64)), (1, 1, 2), params)
    where, pair = np.zeros((2, 3)), np.zeros(1, np.int64)
    label_check(where, (pair, pair + 1, np.ones(1, np.bool_), ones, ones), np.zeros(2, np.int64), 3)
    pair_costs(0, pair + 1, where, (np.ones((2, 2)), np.ones((2, 2)), np.ones((2, 2), np.bool_)))
    two, yes = np.ones((2, 2)), np.ones((2, 2), np.bool_)
    label_tables(
        np.ones(1), np.zeros(2, np.int64), (0.1, True, 1.0, 0.1), (two, yes, two, two), (pair, pair + 1)
    )
    label_scales(where, (pair, pair + 1), (two, two, two), np.zeros(2, np.int64), np.ones(1))
    tri = np.array([[0.0, 0, 0], [100, 0, 0], [0, 80, 0], [50, 50, 20]])
    label_predict(tri, np.arange(3), tri, np.arange(3)[None], (8.0, 0.5))
    label_swaps(where, pair, np.ones((2, 2), np.bool_), (np.ones((2, 2)), np.ones((2, 2)), np.ones((2, 2), np.bool_)),
                (1.0, 0.5))  # fmt: skip
    turn_costs(
        where, (pair, np.zeros(2, np.int64), pair + 1, np.ones((2, 1), np.bool_)), (np.ones((2, 2)),) * 2
    )
