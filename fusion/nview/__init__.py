"""The `nview` fusion mode: N-view triangulation, outlier rejection, a covariance Kalman filter, global assignment.

The package owns `NViewFusion` (`fusion.nview.mode`) and `NViewConfig` (`.config`). It answers the paper's own future work (§V: detect and eliminate wrong
positions when subsystems disagree; weigh by the cameras' viewpoint) by fusing at the level of the 2D blobs of
every camera instead of averaging binocular 3D points (Eq. 11). Per frame set:

1. Predict every marker with a constant-velocity Kalman filter, (n, 6) states and (n, 6, 6) covariances
   (the paper's Step 1 / Eq. 2 with a real covariance instead of the α-β error of Eq. 3).
2. Project each tracked marker into every camera with its 2×2 image covariance S = J P Jᵀ + σ².
3. Per camera, assign blobs to markers by the Hungarian method on the negative log-likelihood d² + ln|S|,
   gated by the Mahalanobis distance d² (the principled ε1 of Step 5).
4. Triangulate each marker from all its assigned views at once (batched DLT, one Gauss–Newton step), then drop
   the worst view while its reprojection error exceeds its threshold (k·σ of the blob, within
   [`reproj_min_px`, `reproj_px`]); a marker left with < `min_views` views
   consistent is not measured this frame (the "wrong position" of §V is eliminated, not averaged in). A blob
   that two predicted markers fall in (flagged merged or not) weighs as a merged one for the marker that took
   it (`double_share`): the fix leans on the cameras that see the two apart.
5. Update the filter with the triangulated point and its covariance from the viewing geometry,
   R = σ² (Σ_c J_cᵀ J_c)⁻¹ (§V's viewpoint factor: two cameras at a narrow angle weigh less along the depth).
6. Acquire from the blobs no marker explained: pairwise ray intersections of blobs in different cameras, kept
   only when blobs in ≥ `acquire_views` cameras support them (a wrong epipolar match rarely reprojects onto a
   blob in a third camera), de-duplicated by blob (each blob in one candidate), then assigned to the coasting
   or lost markers by the Hungarian method on the 3D Mahalanobis distance to their prediction, whose covariance
   grew while coasting (the principled ε2 of Step 6), plus the marker-set cost: a lost marker's *rigid
   partners* (pairs whose distance hardly varies, learnt online) must be at their usual distances from the
   candidate. A lost marker is predicted by the rigid motion (Kabsch) of its partners since it was last seen.
   n is unknown by default: tracks are born with ≥ `acquire_views` cameras (never from a whole merged blob),
   die after `max_lost_s`, and an ID is never reused; with labels (a prior n) the n IDs are reserved and a
   confirmed new candidate takes a plausible lost ID before a never-used one.
7. Feed back (Step 9) to each subsystem the global ID of every local track whose blobs a marker used, and
   `GHOST_ID` for a local track whose two blobs belong to two different markers (a wrong stereo match). Only
   for a caller that passes local tracks: nothing of the result depends on them, so the mode declares
   `uses_local_tracks = False` and `fusion.tracker.Tracker` runs no subsystems for it (`local=[]`, no feedback).

Pixels here are ideal (undistorted) pixels of each camera's K; `fusion.tracker` hands the mode every camera's
blobs and their undistorted normalised coordinates (`uses_blobs = True`). Everything is vectorised over markers,
cameras and blobs; only the de-duplication of new candidates loops, over candidates, when markers appear.

The cost of a frame set grows about linearly with the markers n and the cameras C: beyond a few markers, blobs
are gated by a sorted search instead of against every marker (`gating.gate_px`, `gating.nearest_blob`),
acquisition's ray pairs are pruned by the epipolar constraint (`candidates.pair_candidates`), markers measured together share one snapshot;
the results are the same as by the all-pairs way. Beyond `candidates.POINT_LIMIT` ray-pair points (many cameras
with nothing tracked: 32 cameras' cold start makes ~5,000, 90 ms a frame set) acquisition keeps one per small
cell where ≥ 3 pairs agree (`candidates.multi_pair_points`): 12 ms, the same markers a frame or two later. The one O(n²) part left is the Welford update of the rigid-pair
statistics, n(n − 1)/2 pairs in a few passes over packed arrays.

Modules, one job each: `config` (the options), `state` (every marker's arrays), `noise` (views' weights and
thresholds, σ online), `filter` (the Kalman filter, Steps 1 and 8), `gating` (Steps 2–3: gates and per-camera
assignment), `views` (Step 4: triangulation and outlier rejection), `reid` (the marker set: rigid partners,
anchors, the re-identification cost), `candidates` and `births` (Step 6: acquisition), `blobs` (a frame set's
blobs and the feedback keys of Step 9), `mode` (`NViewFusion.fuse` and its output), `common` (shared helpers).
The state and the steps are one class, `NViewFusion`, built as a chain of bases, one module each: `state` →
`noise` → `filter` → `reid` → `births` → `mode`. The geometry (projection with its Jacobian, the N-view DLT
and its Gauss–Newton step, the cross line of two rays, 3×3 inverses) is `mvcap.geometry`'s.

Not here: the binocular subsystems (`fusion.subsystem`), the paper's α-β filter (`fusion.filter`), scoring.
"""

from __future__ import annotations

from fusion.modes import register_configured_mode
from fusion.nview.config import NViewConfig
from fusion.nview.mode import NViewFusion

__all__ = ["NViewConfig", "NViewFusion"]

register_configured_mode("nview", NViewFusion, NViewConfig)
