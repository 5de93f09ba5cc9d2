"""The `nview` mode's options: noise models and gates (`NViewConfig`, the keys of `--option`)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class NViewConfig:
    """Noise models and gates of the nview mode (ideal pixels, mm, s)."""

    blob_sigma_px: float = 0.5  # centroid noise of one blob (1σ) at the start; then estimated from residuals
    adapt_sigma: bool = True  # estimate the blob noise online from the reprojection residuals
    min_sigma_px: float = 0.02
    merged_sigma_px: float = (
        1.0  # centroid noise of a blob the detector flagged merged (two markers touching)
    )
    split_min_area_px: float = 10.0  # a half of a split merged blob smaller than this makes no new ID
    merged_share: float = (
        0.5  # a marker with no blob shares a merged blob its prediction lies within this many of the blob's
        # radii of (0 = off)
    )
    # A blob a marker took that another marker with no blob in that camera predicts within this many of the blob's
    # radii of, the pair's mean prediction nearer its centroid than the taker's, holds both (a double the detector
    # may not have flagged): the taker's view weighs as a merged blob's (`merged_sigma_px`) (issue 12: the hand's
    # RFIN/RWRB on 85_02 keep their IDs; cmu85_ring 4 -> 0, hybrid_ring 2 -> 0 switches; 0 = off)
    double_share: float = 1.0
    # A newborn's fix that outlier rejection put outside its prediction's gate is fitted again, dropping the
    # view whose removal fits best with the prediction as a prior (dense_ring 13 → 11 switches; cmu85_ring's
    # RMSE 1.13 → 1.14 mm as a sample 32 mm off, a false positive, is now 25 mm off, a match;
    # docs/fusion-modes.md step 4)
    refit_far: bool = True
    # ... and the views a newborn's fix dropped, fitted on their own, replace it when consistent, inside the gate,
    # nearer the prediction and as many: views split two and two between two markers, the pair that reprojects
    # worse may be its own (paper_scene frame 31: LANK's re-acquired track took LHEE's pair 93 mm off where
    # LANK's lay 36 mm off; docs/fusion-modes.md step 4)
    refit_nearer: bool = True
    # A coasting marker that only one camera sees is corrected by that blob (the ray fixes 2 of its 3 directions),
    # inside d² ≤ this on the pixel (2 dof; 0 = off); it stays a prediction (`max_predict_s` still ends it)
    one_view_chi2: float = 9.0
    one_view_clear: float = 3.0
    # ... only this many frames after its last measurement (gait9: Mk20 coasting 7 frames, pulled onto a
    # neighbour's ray, was taken back on the wrong point and its label swapped for 75 frames)
    one_view_frames: int = 6
    gate_floor_px: float = 1.0  # added to the 2D gate's σ: calibration error, blob shape
    gate_chi2: float = 16.0  # 2D Mahalanobis gate (2 dof; 16 ≈ 4σ)
    max_gate_px: float = 30.0  # hard cap of the 2D gate radius
    reproj_px: float = 3.0  # a view reprojecting farther than this from its blob is an outlier, whatever σ
    reproj_min_px: float = 0.5  # ... and one within this never is
    reproj_k_sigma: float = 5.0  # between the two: an outlier beyond k·σ of its blob
    min_views: int = 2  # consistent views a tracked marker needs to be measured
    acquire_views: int = 3  # consistent views a new identity needs (ghost rejection)
    pair_gap_mm: float = 8.0  # acquisition: largest gap between the rays of two blobs
    pair2_ratio: float = 0.5  # a two-view candidate (it may only take back a coasting marker) must reproject
    # within this share of its threshold
    min_ray_angle_deg: float = 3.0  # acquisition: rays closer to parallel triangulate badly
    accel_sigma_mm_s2: float = 20000.0  # process noise: white acceleration of the constant-velocity model
    accel_scale_max: float = (
        4.0  # ... times up to this when the marker's own acceleration is larger (1 = off)
    )
    accel_step_mm: float = 5.0  # ... while ½·that·Δt² (its share of a frame's motion) stays within this
    init_vel_sigma_mm_s: float = 1500.0  # velocity uncertainty of a newly acquired marker
    reacquire_partner_velocity: bool = True  # a lost marker taken back starts at its rigid partners' velocity
    calib_sigma_mm: float = 0.3  # floor of the measurement covariance (calibration error)
    max_predict_s: float = 0.1  # a marker not measured is output as its prediction this long, then lost
    reacquire_chi2: float = 16.0  # 3D Mahalanobis gate (3 dof) to take a coasting or lost marker back
    max_lost_sigma_mm: float = 250.0  # cap of a lost marker's position σ
    min_separation_mm: float = 0.0  # two markers' centres are never closer (0 = the marker diameter)
    min_depth_mm: float = 50.0  # points must be in front of a camera to count in it
    confirm_frames: int = (
        2  # frames in a row a candidate seen in ≥ `acquire_views` cameras needs for a new ID
    )
    confirm_frames_2view: int = 10  # ... and one seen in only two (0 = two views never make a new ID)
    max_speed_mm_s: float = 10000.0  # a tentative marker moves at most this fast between frames
    anchors: int = 3  # a lost marker follows this many rigid partners (or nearest markers) (0 = stays put)
    rigid_min_frames: int = 20  # frames both measured before a pair's distance statistics count
    rigid_std_mm: float = 12.0  # a pair whose distance varies less than this is rigid (same body segment)
    rigid_max_mm: float = 0.0  # ... and its markers are at most this far apart (one segment; 0 = no limit)
    rigid_floor_mm: float = 6.0  # added to a rigid pair's distance σ (noise, skin motion)
    rigid_z2_cap: float = 25.0  # a partner's share of the re-identification cost is at most this (robust)
    ambiguity_margin: float = 0.0  # a re-identification whose runner-up costs < this more waits (0 = off) ...
    defer_frames: int = 6  # ... for at most this many frames in a row (the point is not output meanwhile)
    uncertain_margin: float = (
        4.0  # a re-identification whose runner-up costs < this more is flagged uncertain
    )
    rigid_vouch: int = 2  # rigid partners a two-view candidate needs to take a lost marker back (0 = never)
    vouch_frames: int = 1  # ... seen this many frames in a row (a ghost pair rarely persists)
    rigid_widen: float = 4.0  # a measured rigid partner widens the re-identification gate by this factor
    rigid_check_track: bool = True  # a coasting marker's measurement must pass the marker-set test too
    rigid_missing_cost: float = 9.0  # re-identification cost of each of the `anchors` partners not measured
    # n unknown (no labels given): tracks are born and die, IDs are never reused.
    max_lost_s: float = (
        8.0  # a marker lost this long dies (its ID is retired, its slot reused under a new ID)
    )
    birth_clear: float = (
        2.0  # a candidate within this many marker diameters of a tracked marker (n unknown) ...
    )
    birth_near_frames: int = 10  # ... needs this many frames in a row for a new ID
    initial_slots: int = 32  # slots laid out at the start; they grow as markers appear
    prefer_more_views: bool = True  # a two-view fix gives way to a candidate of ≥ `acquire_views` in its gate
    rescue_two_view: bool = True  # ... also one that uses the two-view fix's own blobs
    # With n unknown a lost marker that learnt rigid partners is taken back only with a measured one's consent
    lost_needs_partner: bool = True
