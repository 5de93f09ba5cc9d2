"""Bad input to the `mvcap` command, as a careless user gives it: every case exits 2 with ONE line on stderr that
names the file or argument at fault, no traceback, no input file changed and no half-written output left.

The corpus: truncated, wrong-shaped, empty and missing .npz files; garbage and cut MCAP; a non-UTF-8 TOML; a
recordings folder that cannot be made; a C3D cut in half (refused: it holds fewer frames than its header
declares); a 1-camera config that `check-config --rig` and `run` both refuse; bad rig JSON; unwritable outputs;
bad numbers; unknown modes, scenes, commands and options.
"""

from __future__ import annotations

import copy
import hashlib
import json
import os
import socket
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.cli import run_mvcap

pytestmark = pytest.mark.slow  # ~60 `mvcap` processes

DATA = Path(__file__).resolve().parent / "data"
DETECTIONS = DATA / "bts_gait9" / "detections_2d.npz"
CALIBRATION = DATA / "bts_gait9" / "calibration.json"
C3D = DATA / "c3d" / "85_02.c3d"
BOARD = DATA / "calib" / "opencv_stereo_chessboard_9x6"
IMAGES = [str(BOARD / f"left0{k}.jpg") for k in (1, 2, 3)]
MOCK_CAMERAS = '[[cameras]]\nurl = "mock://paper/0"\n[[cameras]]\nurl = "mock://paper/1"\n'


@dataclass(frozen=True)
class Corpus:
    inputs: Path  # every bad (and good) input file; none may change
    out: Path  # where outputs are asked for; must stay empty
    busy_port: int  # a port something already listens on


def _make_inputs(d: Path, out: Path) -> None:
    from mvcap.presets import make_preset
    from mvcap.rigfile import save_rig

    raw = DETECTIONS.read_bytes()
    (d / "trunc.npz").write_bytes(raw[: len(raw) // 2])
    (d / "empty.npz").write_bytes(b"")
    table = dict(np.load(DETECTIONS))
    np.savez(d / "xy3.npz", **{**table, "xy": np.zeros((table["xy"].shape[0], 3))})
    np.savez(d / "nocam.npz", **{k: v for k, v in table.items() if k != "cam"})
    np.savez(d / "truth_noxyz.npz", foo=np.zeros(3))
    (d / "truth.txt").write_text("frame,x,y,z\n")
    (d / "garbage.mcap").write_bytes(bytes(range(256)) * 20)
    (d / "half.c3d").write_bytes(C3D.read_bytes()[:270_000])  # 397 of its 810 frames
    (d / "notdir").write_text("a file where a folder should be\n")
    (d / "adir").mkdir()
    (d / "bad.toml").write_bytes(b'schema_version = 1\nrig = "p\xe4per"\n')  # Latin-1, not UTF-8
    (d / "one_cam.toml").write_text(
        'schema_version = 1\nrig = "paper"\n[[cameras]]\nurl = "mock://paper/0"\n'
    )
    for name, folder in (
        ("rec_under_file", d / "notdir" / "rec"),
        ("rec_proc", "/proc/x/rec"),
        ("rec_out", out / "rec"),  # a run that fails must not have made it
    ):
        (d / f"{name}.toml").write_text(
            f'schema_version = 1\n[recording]\nfolder = "{folder}"\n' + MOCK_CAMERAS
        )
    save_rig(make_preset("paper"), d / "rig.json")
    rig = json.loads((d / "rig.json").read_text())
    for name, path, value in (
        ("rig_pairs", ["pairs"], [["a"]]),
        ("rig_K", ["cameras", 0, "K"], [[1, 2], [3, 4]]),
        ("rig_t", ["cameras", 0, "t"], ["x", 0, 0]),
        ("rig_cameras", ["cameras"], ["a", "b"]),
    ):
        bad = copy.deepcopy(rig)
        node = bad
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        (d / f"{name}.json").write_text(json.dumps(bad))
    r = run_mvcap("simulate", "--scene", "walk", "--frames", "10", "--out", str(d / "good.mcap"))
    assert r.returncode == 0, r.stderr
    (d / "cut.mcap").write_bytes((d / "good.mcap").read_bytes()[:3000])
    r = run_mvcap("export", str(d / "good.mcap"), "--format", "trc", "--out", str(d / "good.trc"))
    assert r.returncode == 0, r.stderr
    (d / "cut.trc").write_bytes((d / "good.trc").read_bytes()[:3000])  # 6 of 10 frames
    lines = (d / "good.trc").read_text().splitlines()
    cells = lines[6].split("\t")
    cells[3] = "abc"
    (d / "garbage.trc").write_text("\n".join([*lines[:6], "\t".join(cells), *lines[7:]]) + "\n")


@pytest.fixture(scope="module")
def corpus(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Corpus]:
    inputs = tmp_path_factory.mktemp("inputs")
    out = tmp_path_factory.mktemp("out")
    _make_inputs(inputs, out)
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen()
        yield Corpus(inputs, out, listener.getsockname()[1])


def fingerprint(folder: Path) -> dict[str, str]:
    """Every file under `folder` by relative path: its SHA-256 (folders: "dir")."""
    out = {}
    for p in sorted(folder.rglob("*")):
        out[str(p.relative_to(folder))] = "dir" if p.is_dir() else hashlib.sha256(p.read_bytes()).hexdigest()
    return out


CAL, DET = str(CALIBRATION), str(DETECTIONS)
# (id, argv with {i} = the inputs folder, {o} = the output folder, {port} = a busy port; text stderr must name)
CASES: list[tuple[str, list[str], str]] = [
    # process: detections .npz and MCAP
    ("npz-truncated", ["process", "--detections", "{i}/trunc.npz", "--calibration", CAL, "--out", "{o}/p.mcap"], "trunc.npz"),
    ("npz-xy-3-columns", ["process", "--detections", "{i}/xy3.npz", "--calibration", CAL, "--out", "{o}/p.mcap"], "xy3.npz"),
    ("npz-no-cam", ["process", "--detections", "{i}/nocam.npz", "--calibration", CAL, "--out", "{o}/p.mcap"], "nocam.npz"),
    ("npz-empty", ["process", "--detections", "{i}/empty.npz", "--calibration", CAL, "--out", "{o}/p.mcap"], "empty.npz"),
    ("npz-missing", ["process", "--detections", "{i}/nope.npz", "--calibration", CAL, "--out", "{o}/p.mcap"], "nope.npz"),
    ("npz-is-a-folder", ["process", "--detections", "{i}/adir", "--calibration", CAL, "--out", "{o}/p.mcap"], "adir"),
    ("mcap-garbage", ["process", "--detections", "{i}/garbage.mcap", "--out", "{o}/p.mcap"], "garbage.mcap"),
    ("mcap-cut", ["process", "--detections", "{i}/cut.mcap", "--out", "{o}/p.mcap"], "cut.mcap"),
    ("mode-unknown", ["process", "--detections", DET, "--calibration", CAL, "--mode", "bogus", "--out", "{o}/p.mcap"], "bogus"),
    ("calibration-missing", ["process", "--detections", DET, "--calibration", "{i}/nope.json", "--out", "{o}/p.mcap"], "nope.json"),
    ("rig-pairs-wrong", ["process", "--detections", "{i}/good.mcap", "--calibration", "{i}/rig_pairs.json", "--out", "{o}/p.mcap"], "rig_pairs.json"),
    ("rig-K-2x2", ["process", "--detections", "{i}/good.mcap", "--calibration", "{i}/rig_K.json", "--out", "{o}/p.mcap"], "rig_K.json"),
    ("rig-cameras-strings", ["process", "--detections", "{i}/good.mcap", "--calibration", "{i}/rig_cameras.json", "--out", "{o}/p.mcap"], "rig_cameras.json"),
    ("process-out-unwritable", ["process", "--detections", "{i}/good.mcap", "--out", "/proc/x/p.mcap"], "/proc/x/p.mcap"),
    ("markers-negative", ["process", "--detections", DET, "--calibration", CAL, "--markers", "-3", "--out", "{o}/p.mcap"], "--markers"),
    ("fps-zero", ["process", "--detections", DET, "--calibration", CAL, "--fps", "0", "--out", "{o}/p.mcap"], "--fps"),
    ("partners-negative", ["process", "--detections", DET, "--calibration", CAL, "--partners", "-1", "--out", "{o}/p.mcap"], "--partners"),
    ("option-without-value", ["process", "--detections", "{i}/good.mcap", "--option", "eps1_mm", "--out", "{o}/p.mcap"], "--option"),
    # check-config and run: the config file
    ("toml-not-utf8", ["check-config", "{i}/bad.toml"], "bad.toml"),
    ("toml-missing", ["check-config", "{i}/nope.toml"], "nope.toml"),
    ("toml-is-a-folder", ["check-config", "{i}/adir"], "adir"),
    ("toml-is-json", ["check-config", "{i}/rig.json"], "rig.json"),
    ("check-rig-one-camera", ["check-config", "--rig", "{i}/one_cam.toml"], "one_cam.toml"),
    ("run-toml-not-utf8", ["run", "--config", "{i}/bad.toml", "--port", "0"], "bad.toml"),
    ("run-recordings-under-a-file", ["run", "--config", "{i}/rec_under_file.toml", "--port", "0"], "notdir/rec"),
    ("run-recordings-in-proc", ["run", "--config", "{i}/rec_proc.toml", "--port", "0"], "/proc/x/rec"),
    ("run-one-camera", ["run", "--config", "{i}/one_cam.toml", "--port", "0"], "one_cam.toml"),
    ("run-port-busy", ["run", "--config", "{i}/rec_out.toml", "--port", "{port}"], "{port}"),
    ("run-port-too-big", ["run", "--config", "{i}/rec_out.toml", "--port", "70000"], "--port"),
    # simulate: scenes, rigs, numbers
    ("frames-zero", ["simulate", "--scene", "walk", "--frames", "0", "--out", "{o}/s.mcap"], "--frames"),
    ("frames-negative", ["simulate", "--scene", "walk", "--frames", "-5", "--out", "{o}/s.mcap"], "--frames"),
    ("scene-unknown", ["simulate", "--scene", "bogus", "--frames", "5", "--out", "{o}/s.mcap"], "bogus"),
    ("c3d-cut-in-half", ["simulate", "--scene", "c3d:{i}/half.c3d", "--frames", "5", "--out", "{o}/s.mcap"], "half.c3d"),
    ("c3d-missing", ["simulate", "--scene", "c3d:{i}/nope.c3d", "--frames", "5", "--out", "{o}/s.mcap"], "nope.c3d"),
    ("c3d-garbage", ["simulate", "--scene", "c3d:{i}/garbage.mcap", "--frames", "5", "--out", "{o}/s.mcap"], "garbage.mcap"),
    ("trc-bad-number", ["simulate", "--scene", "trc:{i}/garbage.trc", "--frames", "1", "--out", "{o}/s.mcap"], "garbage.trc"),
    ("trc-cut", ["simulate", "--scene", "trc:{i}/cut.trc", "--frames", "1", "--out", "{o}/s.mcap"], "cut.trc"),
    ("rig-t-not-a-number", ["simulate", "--scene", "walk", "--rig", "{i}/rig_t.json", "--frames", "5", "--out", "{o}/s.mcap"], "rig_t.json"),
    ("ghosts-negative", ["simulate", "--scene", "walk", "--ghosts", "-1", "--frames", "5", "--out", "{o}/s.mcap"], "--ghosts"),
    ("simulate-out-unwritable", ["simulate", "--scene", "walk", "--frames", "5", "--out", "/proc/x/s.mcap"], "/proc/x/s.mcap"),
    # export, evaluate, recover
    ("export-garbage", ["export", "{i}/garbage.mcap", "--format", "c3d", "--out", "{o}/e.c3d"], "garbage.mcap"),
    ("export-empty-file", ["export", "{i}/empty.npz", "--format", "csv", "--out", "{o}/e.csv"], "empty.npz"),
    ("export-missing", ["export", "{i}/nope.mcap", "--format", "trc", "--out", "{o}/e.trc"], "nope.mcap"),
    ("export-out-unwritable", ["export", "{i}/good.mcap", "--format", "c3d", "--out", "/proc/x/e.c3d"], "/proc/x/e.c3d"),
    ("export-out-is-a-folder", ["export", "{i}/good.mcap", "--format", "csv", "--out", "{o}"], "out"),
    ("export-format-unknown", ["export", "{i}/good.mcap", "--format", "xyz", "--out", "{o}/e.xyz"], "--format"),
    ("truth-text-file", ["evaluate", "{i}/good.mcap", "--truth", "{i}/truth.txt"], "truth.txt"),
    ("truth-npz-without-xyz", ["evaluate", "{i}/good.mcap", "--truth", "{i}/truth_noxyz.npz"], "truth_noxyz.npz"),
    ("truth-c3d-cut-in-half", ["evaluate", "{i}/good.mcap", "--truth", "{i}/half.c3d"], "half.c3d"),
    ("truth-scene-unknown", ["evaluate", "{i}/good.mcap", "--truth", "scene:bogus"], "bogus"),
    ("evaluate-json-unwritable", ["evaluate", "{i}/good.mcap", "--truth", "scene:walk", "--json", "/proc/x/e.json"], "/proc/x/e.json"),
    ("recover-garbage", ["recover", "{i}/garbage.mcap", "--out", "{o}/r.mcap"], "garbage.mcap"),
    ("recover-out-unwritable", ["recover", "{i}/cut.mcap", "--out", "/proc/x/r.mcap"], "/proc/x/r.mcap"),
    # calibrate, detect, render, the command line itself
    ("wand-blobs-truncated", ["calibrate", "wand", "--blobs", "{i}/trunc.npz", "--intrinsics", "{i}/rig.json", "--out", "{o}/c.json"], "trunc.npz"),
    ("intrinsics-out-unwritable", ["calibrate", "intrinsics", *IMAGES, "--out", "/proc/x/c.json"], "/proc/x/c.json"),
    ("detect-not-an-image", ["detect", "{i}/garbage.mcap", "--out", "{o}/d.csv"], "garbage.mcap"),
    ("render-out-is-a-file", ["render", "--scene", "walk", "--frames", "1", "--out", "{i}/notdir"], "notdir"),
    ("command-unknown", ["bogus"], "bogus"),
    ("option-unknown", ["export", "{i}/good.mcap", "--format", "csv", "--out", "{o}/e.csv", "--bogus"], "--bogus"),
]  # fmt: skip


@pytest.mark.parametrize(("argv", "named"), [pytest.param(a, n, id=i) for i, a, n in CASES])
def test_bad_input_is_one_line_exit_2_and_changes_nothing(
    corpus: Corpus, argv: list[str], named: str
) -> None:
    fill = {"i": str(corpus.inputs), "o": str(corpus.out), "port": str(corpus.busy_port)}
    args = [a.format(**fill) for a in argv]
    before = fingerprint(corpus.inputs)
    r = run_mvcap(*args, timeout_s=120)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    assert r.stderr.endswith("\n") and r.stderr.count("\n") == 1, r.stderr  # one line
    assert named.format(**fill) in r.stderr, r.stderr
    assert fingerprint(corpus.inputs) == before  # no input file touched, none added
    assert not os.listdir(corpus.out), "an error left output behind"


def test_check_config_rig_refuses_what_run_refuses(corpus: Corpus) -> None:
    """Both commands build the same tracker from the same config, so they agree word for word."""
    config = str(corpus.inputs / "one_cam.toml")
    check = run_mvcap("check-config", "--rig", config)
    run = run_mvcap("run", "--config", config, "--port", "0")
    assert (check.returncode, run.returncode) == (2, 2)
    assert check.stderr.removeprefix("mvcap check-config: ") == run.stderr.removeprefix("mvcap run: ")
    ok = corpus.inputs / "two_cams.toml"
    ok.write_text('schema_version = 1\nrig = "paper"\n' + MOCK_CAMERAS)
    try:
        r = run_mvcap("check-config", "--rig", str(ok))
        assert r.returncode == 0 and "rig paper: 2 cameras" in r.stdout, r.stdout + r.stderr
    finally:
        ok.unlink()


def test_a_whole_c3d_still_loads_and_the_cut_one_says_how_much_is_missing(corpus: Corpus) -> None:
    r = run_mvcap(
        "simulate",
        "--scene",
        f"c3d:{corpus.inputs / 'half.c3d'}",
        "--frames",
        "5",
        "--out",
        str(corpus.out / "x.mcap"),
    )
    assert "holds 397 of the 810 frames its header declares" in r.stderr
    from mvcap.world import get_scene

    assert get_scene(f"c3d:{C3D}").n_frames == 810
