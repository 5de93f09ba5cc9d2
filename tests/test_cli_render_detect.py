"""`mvcap render` and `mvcap detect` through the real console script."""

from __future__ import annotations

import csv
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.cli import run_mvcap

C3D = Path(__file__).parent / "data" / "c3d" / "Walking_Hybrid_1_1.c3d"


def _mvcap(*args: str) -> subprocess.CompletedProcess[str]:
    return run_mvcap(*args, timeout_s=120)


@pytest.mark.slow
def test_render_with_overlay_then_detect(tmp_path: Path) -> None:
    plain, drawn = tmp_path / "plain", tmp_path / "drawn"
    done = _mvcap(
        "render", "--scene", "walk", "--rig", "paper", "--frames", "2", "--start", "7", "--out", str(plain)
    )
    assert done.returncode == 0, done.stderr
    assert "wrote 16 images" in done.stdout
    frames = sorted(p.relative_to(plain).as_posix() for p in plain.rglob("*.png"))
    assert frames == [f"{c}/{k:06d}.png" for c in "abcdefgh" for k in (7, 8)]
    mono = cv2.imread(str(plain / "a" / "000007.png"), cv2.IMREAD_UNCHANGED)
    assert mono is not None and mono.shape == (480, 752)

    done = _mvcap(
        "render", "--scene", "paper", "--frames", "1", "--cameras", "b,e", "--out", str(drawn), "--overlay"
    )
    assert done.returncode == 0, done.stderr
    colour = cv2.imread(str(drawn / "b" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert colour is not None and colour.shape == (480, 752, 3)
    green = (colour[:, :, 1] > 150) & (colour[:, :, 0] < 80) & (colour[:, :, 2] < 80)
    assert green.sum() > 100  # detections are circled in colour
    assert sorted(p.name for p in drawn.iterdir()) == ["b", "e"]

    out = tmp_path / "blobs.csv"
    done = _mvcap("detect", str(plain), "--out", str(out))
    assert done.returncode == 0, done.stderr
    assert "16 images from 8 camera folder(s)" in done.stdout
    with out.open() as handle:
        rows = list(csv.DictReader(handle))
    assert list(rows[0]) == [
        "image",
        "camera",
        "frame",
        "x_px",
        "y_px",
        "area_px",
        "radius_px",
        "roundness",
        "peak",
        "merged",
    ]
    assert {r["camera"] for r in rows} == set("abcdefgh") and {r["frame"] for r in rows} == {"7", "8"}
    per_image = len(rows) / 16
    assert 8 <= per_image <= 25


def test_render_a_c3d_scene_on_a_ring_around_its_motion(tmp_path: Path) -> None:
    done = _mvcap(
        "render",
        "--scene",
        f"c3d:{C3D}",
        "--rig",
        "ring",
        "--frames",
        "1",
        "--start",
        "300",
        "--out",
        str(tmp_path),
    )
    assert done.returncode == 0, done.stderr
    image = cv2.imread(str(tmp_path / "c" / "000300.png"), cv2.IMREAD_GRAYSCALE)
    assert image is not None and int((np.asarray(image) > 100).sum()) > 20  # the walker is in view


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (("render", "--scene", "dance", "--out", "OUT"), "unknown scene 'dance'"),
        (("render", "--scene", "c3d:/no/such/file.c3d", "--out", "OUT"), "no such C3D file"),
        (("render", "--rig", "/no/rig.json", "--out", "OUT"), "no such rig file"),
        (("render", "--frames", "0", "--out", "OUT"), "--frames must be at least 1"),
        (
            ("render", "--scene", "paper", "--start", "590", "--frames", "20", "--out", "OUT"),
            "runs past its end",
        ),
        (("detect", "/no/such/dir", "--out", "OUT/x.csv"), "no such image file or folder"),
        (("detect", "NOTIMG", "--out", "OUT/x.csv"), "not a PNG or JPEG"),
    ],
)
def test_bad_arguments_are_one_line_errors(tmp_path: Path, args: tuple[str, ...], message: str) -> None:
    (tmp_path / "notes.txt").write_text("hello")
    argv = [
        a.replace("OUT", str(tmp_path / "out")).replace("NOTIMG", str(tmp_path / "notes.txt")) for a in args
    ]
    done = _mvcap(*argv)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0] and lines[0].startswith(f"mvcap {args[0]}: error:")
