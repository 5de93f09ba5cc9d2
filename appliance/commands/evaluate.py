"""`mvcap evaluate`: score a recording's fused tracks against truth (a scene, a C3D file or a tracks_3d.npz).

Truth frame i is compared with the recording's frame_index i (simulate and process keep the source's frame
numbers). Figures: 3D RMSE/median/p95 (mm), MOTA, IDF1, ID switches, fragmentations, predicted share, share of
truth tracked (`fusion.scoring`). Not here: the metrics themselves.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

NAME = "evaluate"
HELP = "score a recording against truth: 3D error, MOTA, IDF1, ID switches"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a .mcap recording with fused tracks")
    p.add_argument("--truth", required=True, help="scene:NAME, FILE.c3d or tracks_3d.npz (metres, key xyz)")
    p.add_argument("--rig", help="unused for scoring; accepted for symmetry with simulate")
    p.add_argument("--gate-mm", type=float, default=30.0, help="match gate, mm (default 30)")
    p.add_argument("--exclude-predicted", action="store_true", help="score only measured samples")
    p.add_argument("--json", help="write the figures to this JSON file")


def load_truth(spec: str, seed: int = 0) -> Any:
    """Truth positions (F, M, 3) in mm, NaN = absent, indexed by frame number."""
    import numpy as np

    from mvcap.errors import DataFileError

    if spec.startswith("scene:"):
        from mvcap.world import get_scene

        return get_scene(spec[len("scene:") :], seed).positions_mm
    path = Path(spec)
    if not path.is_file():
        raise DataFileError(path, "no such truth file (give scene:NAME, a .c3d or a tracks_3d.npz)")
    if path.suffix.lower() == ".c3d":
        import ezc3d

        pts = np.asarray(ezc3d.c3d(str(path))["data"]["points"][:3], dtype=np.float64).transpose(2, 1, 0)
        pts[np.all(pts == 0, axis=2)] = np.nan
        return pts
    try:
        d = np.load(path)
        if "xyz_mm" in d.files:
            return d["xyz_mm"].astype(np.float64)
        return d["xyz"].astype(np.float64) * 1000.0  # multiview tracks_3d.npz is in metres
    except (OSError, ValueError, KeyError) as err:
        raise DataFileError(path, f"not a tracks file with xyz (metres) or xyz_mm ({err})") from err


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from appliance.export import fused_arrays
    from appliance.recording import RecordingReader
    from fusion.scoring import score_tracks
    from mvcap.errors import DataFileError
    from mvcap.messages import MarkerClass

    frames, points, classes, _labels, _rate = fused_arrays(
        args.recording, include_predicted=not args.exclude_predicted
    )
    seed = int(RecordingReader(args.recording).meta.get("seed", 0))
    truth = load_truth(args.truth, seed)
    inside = (frames >= 0) & (frames < truth.shape[0])
    if not inside.any():
        raise DataFileError(
            Path(args.recording), f"no frame of the recording lies within the truth's {truth.shape[0]} frames"
        )
    score = score_tracks(
        points[inside], truth[frames[inside]], classes[inside] == MarkerClass.PREDICTED, gate_mm=args.gate_mm
    )
    print(score.table())  # noqa: T201 - CLI output
    if args.json:
        Path(args.json).write_text(
            json.dumps({"recording": args.recording, "truth": args.truth, **score.to_dict()}, indent=1) + "\n"
        )
    _ = np
    return 0
