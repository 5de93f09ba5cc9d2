"""Calibration figures for docs/calibration.md: wand solve accuracy on the paper rig (perturbed start and from
scratch) and a 32-camera ring. Run: .venv/bin/python bench/calibration_wand.py"""

import math
import time

import numpy as np

from calibration.bundle import triangulate_frames
from calibration.solve import calibrate_wand
from calibration.synthetic import compare_rigs, perturb_rig, project_scene
from calibration.wand import WandSpec
from mvcap.geometry import Camera, Rig, look_at
from mvcap.presets import make_preset
from mvcap.world import get_scene


def main() -> None:
    truth = make_preset("paper")
    spec = WandSpec()
    pos = get_scene("wand:frames=6000", 0).positions_mm[::15]
    uv = project_scene(truth, pos, 0.1, seed=1)
    for label, use_init, start in [
        ("perturbed 50 mm / 2 deg", True, perturb_rig(truth, 50, 2, seed=2)),
        ("from scratch", False, truth),
    ]:
        t = time.time()
        cal = calibrate_wand(start, uv, spec, use_initial_poses=use_init)
        dt = time.time() - t
        c = compare_rigs(cal.rig, truth)
        r = cal.report
        clean = project_scene(truth, pos, 0.0)
        L = np.linalg.norm(np.diff(triangulate_frames(cal.rig, clean)[:, [0, 2]], axis=1), axis=2)
        print(
            f"{label}: {dt:.1f}s RMS {r['reprojection_rms_px']:.4f}px pos max {c.position_err_mm.max():.3f}mm angle max {c.angle_err_deg.max():.4f}deg scale {c.scale:.6f} "
            f"wandSD(noisy) {r['wand']['length_sd_mm']:.3f} mean {r['wand']['length_mean_mm']:.3f} wandSD(clean) {L.std():.3f} resid3d {r['residual_3d_mean_mm']:.3f} cov {r['coverage']['share']:.2f} status {r['status']}"
        )
    Lt = np.linalg.norm(np.diff(triangulate_frames(truth, uv)[:, [0, 2]], axis=1), axis=2)
    print("true rig wand SD (noisy)", Lt.std(ddof=1))
    # 32-camera ring
    K = truth.cameras[0].K
    cams = []
    for i in range(32):
        a = 2 * math.pi * i / 32
        centre = np.array([5200 * math.cos(a), 5200 * math.sin(a), 2100 + 600 * (i % 2)])
        R, tt = look_at(centre, np.array([0, 0, 900.0]), np.array([0, 0, 1.0]))
        cams.append(Camera(f"c{i}", i, (752, 480), K, np.zeros(5), R, tt))
    ring = Rig(tuple(cams))
    uv32 = project_scene(ring, pos, 0.1, seed=1)
    t = time.time()
    cal = calibrate_wand(perturb_rig(ring, 50, 2, seed=2), uv32, spec)
    dt = time.time() - t
    c = compare_rigs(cal.rig, ring)
    print(
        f"32-camera ring: {dt:.1f}s RMS {cal.report['reprojection_rms_px']:.4f} pos max {c.position_err_mm.max():.3f} angle {c.angle_err_deg.max():.4f} obs {int(np.isfinite(uv32[..., 0]).sum())}"
    )


if __name__ == "__main__":
    main()
