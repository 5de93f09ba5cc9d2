"""Detection in worker processes with the frames in shared memory (`appliance.detect_pool`), the offline
path on both cores: the same blobs, in the same order, as detecting in one process; `mvcap simulate
--workers 2` records the same fused take."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from appliance.detect_pool import SharedFrameDetector
from appliance.export import fused_arrays
from cli.main import main
from drivers.mock import MockRenderer
from mvcap.detection import detect_blobs
from mvcap.errors import ConfigError
from mvcap.presets import make_preset
from mvcap.world import get_scene


def test_workers_give_the_same_blobs_in_order_as_one_process() -> None:
    rig = make_preset("paper")
    renderer = MockRenderer(rig, get_scene("walk"), seed=0, ghosts_per_frame=2.0)
    ids = [c.id for c in rig.cameras]
    sets = [(f, f * 1000, [renderer.render(c, f) for c in range(len(ids))]) for f in range(40, 70)]
    w, h = rig.cameras[0].image_size
    with SharedFrameDetector(ids, (h, w), n_workers=2) as pool:
        got = list(pool.detect_sets(iter(sets)))
        with pytest.raises(ConfigError, match=r"camera .* is uint8 \(10, 10\)"):
            list(pool.detect_sets([(0, 0, [np.zeros((10, 10), np.uint8)] * len(ids))]))
    assert [f for f, _ in got] == [f for f, _, _ in sets]
    for (f, blobs), (_, t_ns, images) in zip(got, sets, strict=True):
        for b, img, cid in zip(blobs, images, ids, strict=True):
            ref = detect_blobs(img, cid, f, t_ns)
            assert (b.camera_id, b.frame_index, b.t_ns) == (cid, f, t_ns)
            np.testing.assert_array_equal(b.xy_px, ref.xy_px)
            np.testing.assert_array_equal(b.area_px, ref.area_px)


@pytest.mark.slow
def test_simulate_with_two_workers_records_the_same_take(tmp_path: Path) -> None:
    outs = {}
    for workers in (0, 2):
        out = tmp_path / f"walk_{workers}.mcap"
        args = ["simulate", "--scene", "walk", "--rig", "paper", "--frames", "60", "--start", "100"]
        assert main([*args, "--workers", str(workers), "--out", str(out)]) == 0
        outs[workers] = fused_arrays(out, include_predicted=True)
    (fa, pa, ca, la, _), (fb, pb, cb, lb, _) = outs[0], outs[2]
    np.testing.assert_array_equal(fa, fb)
    np.testing.assert_array_equal(ca, cb)
    assert la == lb and len(fa) == 60
    np.testing.assert_array_equal(pa, pb)


def test_a_script_without_a_main_guard_is_told_why_its_workers_ended(tmp_path: Path) -> None:
    script = tmp_path / "no_guard.py"  # spawned workers re-import it, and its pool start fails in them
    script.write_text(
        "from appliance.detect_pool import SharedFrameDetector\n"
        "with SharedFrameDetector([0], (8, 8), n_workers=1):\n"
        "    pass\n"
    )
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    res = subprocess.run(
        [sys.executable, str(script)], check=False, capture_output=True, text=True, timeout=120, env=env
    )
    assert res.returncode != 0
    assert "detection worker 0 ended before it was ready" in res.stderr
    assert "if __name__ == '__main__':" in res.stderr
