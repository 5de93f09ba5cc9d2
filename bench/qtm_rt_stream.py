"""Benchmark: the QTM RT stream of a live `mvcap run` beside its WebSocket, with Qualisys' own client.

    .venv/bin/python -m bench.qtm_rt_stream [--fps 240] [--cameras 8] [--seconds 10] [--warmup 5] [--out DIR]
    .venv/bin/python -m bench.qtm_rt_stream --client PORT    # the qtm-rt client process alone (see below)

Starts `mvcap run` with replay cameras (`replay://mock/paper/<i>`, frames held in memory) and `[qtm_rt]`, one
WebSocket client and one `qtm-rt` 3.1.0 client streaming every frame's 3D and 6D (`bench.live.QtmClient`), and
prints, over the window: frame set complete → qtm-rt received (p50/p99), the same for the WebSocket client, the
latency the QTM stream adds over the WebSocket (per frame, qtm-rt's receipt − the WebSocket client's), the
frames the WebSocket got that qtm-rt did not, and the CPU time the server spent packing and writing a frame.
`mvcap bench` measures the same in its 240 fps, 8-camera replay run (`qtm_rt` in that run's entry, a row in
bench.md).

`--client PORT` is the qtm-rt client as `bench.live.QtmClient` runs it, in a process of its own (its own GIL,
so neither client's work delays the other's receipt; CLOCK_MONOTONIC is system-wide, so the receive times
compare): it connects to 127.0.0.1:PORT, streams every frame's 3D and 6D, prints `ready` (or `error <why>`),
keeps (frame number, monotonic ns at `on_packet`) until a line or EOF on stdin, then stops streaming and prints
one JSON line: `frames`, `total`, `cpu_ns` (its process CPU time while streaming).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


async def _client_session(port: int) -> dict[str, Any]:
    import qtm_rt

    frames: list[tuple[int, int]] = []

    def on_packet(packet: Any) -> None:
        frames.append((int(packet.framenumber), time.monotonic_ns()))

    conn = None
    for _ in range(10):  # a loaded machine may answer late: retry (qtm-rt returns None or times out)
        with contextlib.suppress(TimeoutError, OSError):
            conn = await qtm_rt.connect("127.0.0.1", port=port, version="1.25", timeout=5)
        if conn is not None:
            break
        await asyncio.sleep(0.5)
    if conn is None:
        raise ConnectionError(f"qtm-rt could not connect to the QTM RT server on port {port}")
    await conn.stream_frames("allframes", ["3d", "6d"], on_packet)
    cpu0_ns = time.process_time_ns()
    print("ready", flush=True)
    await asyncio.get_running_loop().run_in_executor(None, sys.stdin.readline)  # until told, or EOF
    cpu_ns = time.process_time_ns() - cpu0_ns
    total = len(frames)
    await conn.stream_frames_stop()
    conn.disconnect()
    return {"frames": frames, "total": total, "cpu_ns": cpu_ns}


def client_main(port: int) -> int:
    try:
        result = asyncio.run(_client_session(port))
    except Exception as err:  # told to the parent, which reports it
        print(f"error {type(err).__name__}: {err}", flush=True)
        return 1
    print(json.dumps(result), flush=True)
    return 0


def main() -> int:
    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--fps", type=float, default=240.0)
    p.add_argument("--cameras", type=int, default=8)
    p.add_argument("--seconds", type=float, default=10.0, help="measuring window (s)")
    p.add_argument("--warmup", type=float, default=5.0, help="after the first fused frame set (s)")
    p.add_argument("--out", help="work folder (default: a temporary one)")
    p.add_argument("--client", type=int, metavar="PORT", help="only run the qtm-rt client process")
    args = p.parse_args()
    if args.client is not None:
        return client_main(args.client)
    from bench.live import LiveSetup, live_session

    with tempfile.TemporaryDirectory(prefix="mvcap-qtm-bench-") as tmp:
        work = Path(args.out or tmp)
        setup = LiveSetup("qtm_rt", "replay", args.cameras, "paper", 48, qtm_rt=True)
        res = live_session(args.fps, args.seconds, args.warmup, work, setup=setup)["live"]
    keep = ("fps", "cameras", "seconds", "messages", "fused_per_s", "dropped", "qtm_rt", "load_average")
    print(json.dumps({k: res.get(k) for k in keep}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
