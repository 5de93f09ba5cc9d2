"""Benchmark: the QTM RT stream of a live `mvcap run` beside its WebSocket, with Qualisys' own client.

    .venv/bin/python -m bench.qtm_rt_stream [--fps 240] [--cameras 8] [--seconds 10] [--warmup 5] [--out DIR]

Starts `mvcap run` with replay cameras (`replay://mock/paper/<i>`, frames held in memory) and `[qtm_rt]`, one
WebSocket client and one `qtm-rt` 3.1.0 client streaming every frame's 3D and 6D (`bench.live.QtmClient`), and
prints, over the window: frame set complete → qtm-rt received (p50/p99), the same for the WebSocket client, the
latency the QTM stream adds over the WebSocket (per frame, qtm-rt's receipt − the WebSocket client's), and the
frames the WebSocket got that qtm-rt did not. `mvcap bench` measures the same in its 240 fps, 8-camera replay
run (`qtm_rt` in that run's entry, a row in bench.md).
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

from bench.live import LiveSetup, live_session


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--fps", type=float, default=240.0)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--seconds", type=float, default=10.0, help="measuring window (s)")
    p.add_argument("--warmup", type=float, default=5.0, help="after the first fused frame set (s)")
    p.add_argument("--out", help="work folder (default: a temporary one)")
    args = p.parse_args()
    with tempfile.TemporaryDirectory(prefix="mvcap-qtm-bench-") as tmp:
        work = Path(args.out or tmp)
        setup = LiveSetup("qtm_rt", "replay", args.cameras, "paper", 48, qtm_rt=True)
        res = live_session(args.fps, args.seconds, args.warmup, work, setup=setup)["live"]
    keep = ("fps", "cameras", "seconds", "messages", "fused_per_s", "dropped", "qtm_rt", "load_average")
    print(json.dumps({k: res.get(k) for k in keep}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
