"""`mvcap calibrate`: intrinsics, stereo pairs, the whole rig (wand or board) and the ground plane.

Sub-commands: `intrinsics` (board images → one-camera rig file with K, dist, image_size, rms_px), `stereo`
(left/right images → two-camera rig), `wand` (wand blobs from a recording or a blob table → rig + report),
`board` (corner CSV → rig + report), `videos` (board videos → intrinsics, rig, report), `ground` (L-frame →
rig moved onto the floor). Reading the inputs is `appliance.calibration_inputs`; the solvers live in
`calibration`. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cli.options import positive_int

if TYPE_CHECKING:
    from calibration.boards import BoardSpec
    from calibration.ground import LFrameSpec
    from mvcap.geometry import Camera

NAME = "calibrate"
HELP = "calibrate cameras: intrinsics, stereo pairs, the whole rig by wand or board, the ground plane"


def _board_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--pattern", choices=("chessboard", "charuco"), default="chessboard")
    p.add_argument(
        "--board", default="9x6", help="COLSxROWS: inner corners (chessboard) or squares (charuco)"
    )
    p.add_argument("--square", type=float, default=1.0, help="square side (mm, or any unit for intrinsics)")
    p.add_argument("--marker", type=float, default=0.0, help="ChArUco marker side (default 0.75 × square)")
    p.add_argument("--dict", default="DICT_4X4_50", help="ChArUco ArUco dictionary")


def _config_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config",
        help="TOML file (the appliance config, or just its [calibration] table) whose [calibration.thresholds] set the report's pass/warn/fail limits",
    )


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="calibrate_command", metavar="WHAT", required=True)
    p = sub.add_parser("intrinsics", help="one camera's K and distortion from board images")
    _board_args(p)
    p.add_argument("images", nargs="+", help="image files of the board")
    p.add_argument("--name", default="cam0", help="camera name in the rig file")
    p.add_argument("--out", required=True, help="rig JSON file to write")

    p = sub.add_parser("stereo", help="a binocular pair from synchronised board image pairs")
    _board_args(p)
    p.add_argument("--left", nargs="+", required=True)
    p.add_argument("--right", nargs="+", required=True)
    p.add_argument("--intrinsics", nargs=2, metavar=("LEFT_RIG", "RIGHT_RIG"), help="fixed intrinsics")
    p.add_argument("--out", required=True)

    p = sub.add_parser("wand", help="the whole rig from a wand waved through the volume")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--recording", help="MCAP recording with the wand blobs")
    src.add_argument("--blobs", help="NPZ blob table with frame, cam, xy (as detections_2d.npz)")
    p.add_argument("--intrinsics", help="rig file with the cameras and intrinsics (poses ignored)")
    p.add_argument("--init", help="rig file whose poses start the solve (default: solve from scratch)")
    p.add_argument("--wand", default="0,120,500", help="marker positions along the wand, mm")
    p.add_argument("--refine-intrinsics", action="store_true", help="also refine fx, fy, cx, cy, k1, k2")
    p.add_argument(
        "--max-frames", type=positive_int, default=3000, help="use at most this many wand frames (evenly)"
    )
    p.add_argument(
        "--min-shared", type=positive_int, default=15, help="wand frames a camera must share with another"
    )
    p.add_argument("--out", required=True)
    p.add_argument("--report", help="write the quality report JSON here")
    _config_arg(p)

    p = sub.add_parser("board", help="the whole rig from board corners seen by several cameras")
    p.add_argument(
        "--observations",
        required=True,
        help="CSV: "
        + ",".join(("frame", "camera", "point_id", "x_px", "y_px", "board_x", "board_y", "board_z")),
    )
    p.add_argument("--intrinsics", required=True, help="rig file with the cameras and intrinsics")
    p.add_argument("--out", required=True)
    p.add_argument("--report")
    _config_arg(p)

    p = sub.add_parser("videos", help="intrinsics and the whole rig from each camera's video of a board")
    p.add_argument(
        "--board", required=True, help="board file: caliscope's charuco.toml or mvcap's board.json"
    )
    p.add_argument("--videos", required=True, help="folder with one video (or image folder) per camera")
    p.add_argument("--timestamps", help="caliscope timestamps.csv (default: the folder's, else frame index)")
    p.add_argument(
        "--refine-intrinsics",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="refine every camera's fx, fy, cx, cy and k1..k3 with the rig (default; the intrinsics come from "
        "these same videos); --no-refine-intrinsics keeps them as each camera's own calibration gave them",
    )
    p.add_argument(
        "--max-views", type=positive_int, default=40, help="board views used for each camera's intrinsics"
    )
    p.add_argument("--observations", help="also write the detected corners here (board CSV)")
    p.add_argument(
        "--compare", help="also score this rig on the same detections (camera_array.toml or rig JSON)"
    )
    p.add_argument("--out", required=True)
    p.add_argument("--report")
    _config_arg(p)

    p = sub.add_parser("ground", help="set floor and origin from an L-frame")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--recording", help="MCAP recording of the L-frame on the floor")
    src.add_argument("--blobs", help="NPZ blob table of the L-frame")
    src.add_argument("--points", help="CSV or JSON of the 3 or 4 marker positions x,y,z (mm)")
    p.add_argument("--rig", required=True, help="the calibrated rig to move")
    p.add_argument(
        "--lframe",
        default="long=600,short=400,mid=200,height=8",
        help="L-frame geometry in mm (mid=0: three markers)",
    )
    p.add_argument("--out", required=True)


def _progress(fraction: float, message: str) -> None:
    print(f"[{100 * fraction:5.1f} %] {message}", file=sys.stderr, flush=True)  # noqa: T201 - CLI progress


def _say(text: str) -> None:
    print(text)  # noqa: T201 - the command's report


def _board_spec(args: argparse.Namespace) -> BoardSpec:
    from calibration.boards import BoardSpec, parse_board_size

    return BoardSpec(args.pattern, parse_board_size(args.board), args.square, args.marker, args.dict)


def _write_json(path: str, data: dict[str, Any]) -> None:
    from mvcap.errors import DataFileError

    try:
        Path(path).write_text(json.dumps(data, indent=1) + "\n")
    except OSError as err:
        raise DataFileError(path, f"cannot write it ({err.strerror or err})") from err


def _run_intrinsics(args: argparse.Namespace) -> int:
    from calibration.intrinsics import calibrate_intrinsics
    from mvcap.rigfile import rig_to_dict

    res = calibrate_intrinsics(args.images, _board_spec(args))
    data = rig_to_dict(res.rig(args.name))
    data["cameras"][0]["rms_px"] = res.rms_px
    _write_json(args.out, data)
    K = res.K
    _say(f"{args.name}: {len(res.views.names)} of {len(args.images)} images used, RMS {res.rms_px:.5f} px")
    _say(
        f"  fx {K[0, 0]:.2f} fy {K[1, 1]:.2f} cx {K[0, 2]:.2f} cy {K[1, 2]:.2f}  dist {res.dist.round(5).tolist()}"
    )
    for name in res.views.missed:
        _say(f"  board not found: {name}")
    _say(f"wrote {args.out}")
    return 0


def _load_camera(path: str, index: int = 0) -> Camera:
    from mvcap.rigfile import load_rig

    return load_rig(path).cameras[index]


def _run_stereo(args: argparse.Namespace) -> int:
    from calibration.stereo import calibrate_stereo
    from mvcap.rigfile import save_rig

    left = right = None
    if args.intrinsics:
        left, right = _load_camera(args.intrinsics[0]), _load_camera(args.intrinsics[1])
    res = calibrate_stereo(args.left, args.right, _board_spec(args), left, right)
    save_rig(res.rig(), args.out)
    _say(
        f"stereo: {res.pairs_used} pairs, RMS {res.rms_px:.5f} px, baseline {res.baseline:.4f} "
        f"(units of --square), T {res.T.round(4).tolist()}"
    )
    _say(f"wrote {args.out}")
    return 0


def _run_wand(args: argparse.Namespace) -> int:
    import numpy as np

    from appliance.calibration_inputs import cameras_rig, load_framesets, report_thresholds
    from calibration.bundle import BundleOptions
    from calibration.report import format_report
    from calibration.solve import calibrate_wand
    from calibration.wand import WandSpec, wand_observations
    from mvcap.errors import CalibrationError
    from mvcap.rigfile import save_rig

    spec = WandSpec.parse(args.wand)
    framesets, recorded = load_framesets(args.recording, args.blobs)
    rig = cameras_rig(args.init or args.intrinsics, recorded)
    uv, _ = wand_observations(framesets, rig, spec)
    _progress(0.0, f"wand found in {uv.shape[0]} of {len(framesets)} frame sets")
    if uv.shape[0] == 0:
        raise CalibrationError(
            "no frame set shows the wand; check --wand (marker spacing in mm) and the blobs"
        )
    if uv.shape[0] > args.max_frames:
        uv = uv[np.linspace(0, uv.shape[0] - 1, args.max_frames).astype(int)]
    cal = calibrate_wand(
        rig,
        uv,
        spec,
        use_initial_poses=bool(args.init),
        options=BundleOptions(refine_intrinsics=args.refine_intrinsics),
        min_shared=args.min_shared,
        progress=_progress,
        thresholds=report_thresholds(args.config),
    )
    save_rig(cal.rig, args.out)
    if args.report:
        _write_json(args.report, cal.report)
    _say(format_report(cal.report))
    _say(f"wrote {args.out}" + (f" and {args.report}" if args.report else ""))
    return 0 if cal.report["status"] != "fail" else 1


def _run_board(args: argparse.Namespace) -> int:
    from appliance.calibration_inputs import report_thresholds
    from calibration.board import calibrate_board, read_board_csv
    from calibration.report import format_report
    from mvcap.rigfile import load_rig, save_rig

    rig = load_rig(args.intrinsics)
    cal = calibrate_board(
        rig,
        read_board_csv(args.observations, rig),
        progress=_progress,
        thresholds=report_thresholds(args.config),
    )
    save_rig(cal.rig, args.out)
    if args.report:
        _write_json(args.report, cal.report)
    _say(format_report(cal.report))
    _say(f"wrote {args.out}")
    return 0 if cal.report["status"] != "fail" else 1


def _run_videos(args: argparse.Namespace) -> int:
    from appliance.calibration_inputs import report_thresholds
    from calibration.charuco import write_board_csv
    from calibration.report import format_report
    from calibration.videos import calibrate_video_folder, compare_with, format_summary
    from mvcap.rigfile import save_rig

    cal = calibrate_video_folder(
        args.board,
        args.videos,
        args.timestamps,
        args.refine_intrinsics,
        report_thresholds(args.config),
        _progress,
        args.max_views,
    )
    if args.compare:
        cal.report["compare"] = compare_with(cal, args.compare)
    save_rig(cal.rig, args.out)
    if args.report:
        _write_json(args.report, cal.report)
    if args.observations:
        write_board_csv(args.observations, cal.observations, [c.name for c in cal.rig.cameras])
    _say(format_summary(cal))
    _say(format_report(cal.report))
    _say(f"wrote {args.out}" + "".join(f" and {f}" for f in (args.report, args.observations) if f))
    return 0 if cal.report["status"] != "fail" else 1


def _lframe_spec(text: str) -> LFrameSpec:
    from calibration.ground import LFrameSpec
    from mvcap.errors import ConfigError

    values: dict[str, float] = {}
    for item in filter(None, text.split(",")):
        key, _, value = item.partition("=")
        if key not in ("long", "short", "mid", "height"):
            raise ConfigError(f"--lframe: unknown key {key!r}; use long=,short=,mid=,height= (mm)")
        try:
            values[f"{key}_mm"] = float(value)
        except ValueError as err:
            raise ConfigError(f"--lframe: {key} must be a number of mm, got {value!r}") from err
    return LFrameSpec(**values)


def _run_ground(args: argparse.Namespace) -> int:
    from appliance.calibration_inputs import load_framesets, read_points
    from calibration.ground import lframe_points, set_ground
    from mvcap.rigfile import load_rig, save_rig

    rig = load_rig(args.rig)
    spec = _lframe_spec(args.lframe)
    if args.points:
        pts = read_points(args.points)
    else:
        framesets, _ = load_framesets(args.recording, args.blobs)
        pts = lframe_points(rig, framesets[:200])
    moved, summary = set_ground(rig, pts, spec)
    save_rig(moved, args.out)
    _say(
        f"ground set from {len(pts)} L-frame markers (fit {summary['lframe_fit_mm']:.2f} mm); "
        f"rotated by {summary['rotation_applied_deg']:.2f}°; wrote {args.out}"
    )
    return 0


def run(args: argparse.Namespace) -> int:
    handlers = {
        "intrinsics": _run_intrinsics,
        "stereo": _run_stereo,
        "wand": _run_wand,
        "board": _run_board,
        "videos": _run_videos,
        "ground": _run_ground,
    }
    return handlers[args.calibrate_command](args)
