"""`mvcap evaluate`: score a recording's fused tracks against truth (a scene, a C3D file or a tracks_3d.npz).

Truth frame i is compared with the recording's frame_index i (simulate and process keep the source's frame
numbers). Figures: 3D RMSE/median/p95 (mm), MOTA, IDF1, ID switches, fragmentations, predicted share, share of
truth tracked (`fusion.scoring`). Not here: reading truth, lining it up, the uncertain moments and the body scores
(`appliance.evaluation`), the metrics.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from cli.options import positive_float

NAME = "evaluate"
HELP = "score a recording against truth: 3D error, MOTA, IDF1, ID switches"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("recording", help="a .mcap recording with fused tracks")
    p.add_argument("--truth", help="scene:NAME, FILE.c3d or tracks_3d.npz (metres, key xyz)")
    p.add_argument(
        "--uncertain", action="store_true",
        help="list the take's uncertain moments (where the tracker chose between close hypotheses); "
        "no truth needed",
    )  # fmt: skip
    p.add_argument("--rig", help="unused for scoring; accepted for symmetry with simulate")
    p.add_argument("--gate-mm", type=positive_float, default=30.0, help="match gate, mm (default 30)")
    p.add_argument("--exclude-predicted", action="store_true", help="score only measured samples")
    p.add_argument(
        "--cut-jumps-mm", type=positive_float, default=None,
        help="cut a truth label into separate identities wherever it jumps more than this in one frame "
        "(vendor labels that move between markers, e.g. 30 for BTS); with --labels, a truth label's name is "
        "scored only up to its first such jump after --labels-from",
    )  # fmt: skip
    p.add_argument(
        "--labels", action="store_true",
        help="also score the marker labels (a take labelled with --markerset): shares of fused samples "
        "correctly, wrongly and not labelled against the truth's names",
    )  # fmt: skip
    p.add_argument(
        "--labels-from", type=int, default=0, metavar="FRAME",
        help="score labels from this frame on (e.g. after the frames a marker set was learned on)",
    )  # fmt: skip
    p.add_argument("--json", help="write the figures to this JSON file")


def run(args: argparse.Namespace) -> int:
    from appliance.evaluation import evaluate_recording, recorded_body_scores, uncertain_moments
    from mvcap.errors import ConfigError

    if args.uncertain:
        moments = uncertain_moments(args.recording)
        print(f"{len(moments)} uncertain moments")  # noqa: T201 - CLI output
        for a, b, i, lab in moments:
            print(f"frames {a}-{b}  ID {i}  {lab}")  # noqa: T201 - CLI output
        if not args.truth:
            return 0
    if not args.truth:
        raise ConfigError("--truth is required (or --uncertain to list the uncertain moments)")

    score = evaluate_recording(
        args.recording,
        args.truth,
        gate_mm=args.gate_mm,
        include_predicted=not args.exclude_predicted,
        cut_jumps_mm=args.cut_jumps_mm or 0.0,
    )
    print(score.table())  # noqa: T201 - CLI output
    label_score = None
    if args.labels:
        from appliance.evaluation import evaluate_labels

        label_score = evaluate_labels(
            args.recording, args.truth, args.gate_mm, args.labels_from, cut_jumps_mm=args.cut_jumps_mm or 0.0
        )
        print(label_score.table())  # noqa: T201 - CLI output
    bodies = recorded_body_scores(args.recording, args.truth)
    if bodies:
        from appliance.evaluation import body_scores_table

        print(body_scores_table(bodies))  # noqa: T201 - CLI output
    if args.json:
        from mvcap.errors import DataFileError

        figures = {"recording": args.recording, "truth": args.truth, **score.to_dict()}
        if bodies:
            figures["rigid_bodies"] = [b.to_dict() for b in bodies]
        if label_score is not None:
            figures["labels"] = dataclasses.asdict(label_score)
        try:
            Path(args.json).write_text(json.dumps(figures, indent=1) + "\n")
        except OSError as err:
            raise DataFileError(
                args.json, f"--json: cannot write the figures ({err.strerror or err})"
            ) from err
    return 0
