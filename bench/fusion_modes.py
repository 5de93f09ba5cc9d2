"""Benchmark: fusion speed of each mode from recorded 2D blobs (no rendering, no detection, no recording).

    .venv/bin/python bench/fusion_modes.py REC.mcap [--modes paper nview] [--repeat 1]

Replays the blobs of a recording (e.g. from `mvcap simulate --scene walk --rig ring --ghosts 2`) through
`fusion.tracker.Tracker` and prints, per mode, frame sets per second of the fusion centre alone
(`Tracker.last_step_ns["fusion_ns"]`), of what comes before it (undistortion and the binocular subsystems;
for `nview`, which runs no subsystems, the undistortion only), and of the whole step. One core.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from appliance.recording import RecordingReader
from fusion.tracker import Tracker


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("recording")
    p.add_argument("--modes", nargs="+", default=["paper", "nview"])
    p.add_argument("--repeat", type=int, default=1)
    args = p.parse_args()
    rec = RecordingReader(args.recording)
    rig = rec.rig()
    if rig is None:
        raise SystemExit(f"{args.recording}: holds no rig")
    frames = list(rec.blobs_by_frame())
    rate = float(rec.meta.get("rate_hz", 120.0))
    n_blobs = np.mean([sum(len(b) for b in blobs) for _, blobs in frames])
    print(
        f"{len(frames)} frame sets, {len(rig.cameras)} cameras, {len(rec.labels)} markers, {n_blobs:.0f} blobs/set"
    )
    for mode in args.modes:
        fusion_ns, sub_ns, total_ns = [], [], []
        for _ in range(args.repeat):
            tracker = Tracker(rig, rec.labels, mode=mode, rate_hz=rate)
            for f, blobs in frames:
                t0 = time.perf_counter_ns()
                tracker.step(blobs, f, 0)
                total_ns.append(time.perf_counter_ns() - t0)
                fusion_ns.append(tracker.last_step_ns["fusion_ns"])
                sub_ns.append(tracker.last_step_ns["subsystems_ns"])
        skip = len(frames) // 10  # leave out the start-up (every marker acquired at once)
        fu, su, to = (np.median(x[skip:]) for x in (fusion_ns, sub_ns, total_ns))
        print(
            f"{mode:>6}: fusion {1e9 / fu:8.0f} sets/s ({fu / 1e3:6.0f} µs median), "
            f"undistort+subsystems {1e9 / su:6.0f} sets/s, whole step {1e9 / to:6.0f} sets/s"
        )


if __name__ == "__main__":
    main()
