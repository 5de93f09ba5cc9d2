"""What the operator page's greyscale thumbnails cost the appliance: CPU of `mvcap run` (its process and its
capture nodes) per `GET /cameras/{id}/image`, and so at the page's rate (one thumbnail per second in all: the
cameras in turn, every other one the enlarged camera's).

Owns `measure(...)`: a real `mvcap run` (`bench.harness.MvcapRun`) on mock cameras; its process tree's CPU
time (/proc utime + stime) over a quiet window, then over `requests` back-to-back image requests; the cost of
one request is the CPU above the quiet rate, divided by the requests. NOT here: what the page does with the
JPEG (the browser decodes it, on the operator's machine).

    .venv/bin/python -m bench.page_thumbnails [--cameras 4] [--requests 300]
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from bench.harness import MvcapRun

PAGE_RATE_HZ = 1.0
"""Image requests per second the page makes (`THUMB_PERIOD_MS` in web/static/app.js), only while the camera
screen is shown."""
_TICK = os.sysconf("SC_CLK_TCK")


def _tree_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) of `pid` and every process whose parent is in the tree (the capture nodes)."""
    parents: dict[int, int] = {}
    cpu: dict[int, float] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2 :].split()
        parents[int(entry)] = int(fields[1])
        cpu[int(entry)] = (int(fields[11]) + int(fields[12])) / _TICK
    tree, grew = {pid}, True
    while grew:
        more = {p for p, pp in parents.items() if pp in tree} - tree
        grew = bool(more)
        tree |= more
    return sum(cpu.get(p, 0.0) for p in tree)


def _config(folder: Path, cameras: int, fps_hz: float) -> Path:
    lines = ["schema_version = 1", 'rig = "paper"', 'scene = "walk"', "[capture]", f"fps_hz = {fps_hz}",
             "[recording]", f'folder = "{folder / "takes"}"', "min_free_mb = 1.0", "[server]",
             'host = "127.0.0.1"']  # fmt: skip
    for i in range(cameras):
        lines += ["[[cameras]]", f'url = "mock://paper/{i}"']
    path = folder / "mvcap.toml"
    path.write_text("\n".join(lines) + "\n")
    return path


def _wait_for_frames(url: str, cameras: int, timeout_s: float = 60.0) -> None:
    """Until every camera has a frame to show (404 before its first)."""
    end = time.monotonic() + timeout_s
    for i in range(cameras):
        while True:
            try:
                urllib.request.urlopen(f"{url}/api/v1/cameras/{i}/image", timeout=10).read()
                break
            except urllib.error.HTTPError:
                if time.monotonic() > end:
                    raise
                time.sleep(0.2)


def measure(
    cameras: int = 4, fps_hz: float = 60.0, requests: int = 300, quiet_s: float = 10.0
) -> dict[str, float]:
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        with MvcapRun(_config(folder, cameras, fps_hz), folder / "run.log", port=0) as run:
            pid = run.pid
            url = run.url
            _wait_for_frames(url, cameras)
            time.sleep(2.0)
            c0, t0 = _tree_cpu_s(pid), time.monotonic()
            time.sleep(quiet_s)
            c1, t1 = _tree_cpu_s(pid), time.monotonic()
            quiet_rate = (c1 - c0) / (t1 - t0)
            size = 0
            for k in range(requests):
                with urllib.request.urlopen(
                    f"{url}/api/v1/cameras/{k % cameras}/image?quality=60", timeout=10
                ) as r:
                    size += len(r.read())
            c2, t2 = _tree_cpu_s(pid), time.monotonic()
    per_request_s = max(0.0, (c2 - c1) - quiet_rate * (t2 - t1)) / requests
    return {
        "cameras": cameras,
        "fps_hz": fps_hz,
        "quiet_cpu_cores": round(quiet_rate, 3),
        "requests": requests,
        "mean_jpeg_bytes": round(size / requests),
        "cpu_ms_per_image": round(per_request_s * 1e3, 3),
        "page_rate_hz": PAGE_RATE_HZ,
        "page_cpu_percent_of_a_core": round(100 * per_request_s * PAGE_RATE_HZ, 3),
    }


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--cameras", type=int, default=4)
    p.add_argument("--fps", type=float, default=60.0)
    p.add_argument("--requests", type=int, default=300)
    args = p.parse_args()
    print(json.dumps(measure(args.cameras, args.fps, args.requests), indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
