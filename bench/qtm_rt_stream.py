"""Benchmark: the QTM RT stream of a live `mvcap run` beside its WebSocket, with Qualisys' own client.

    .venv/bin/python -m bench.qtm_rt_stream [--fps 240] [--cameras 8] [--seconds 10] [--warmup 5] [--out DIR]
    .venv/bin/python -m bench.qtm_rt_stream --client PORT    # the qtm-rt client process alone (see below)

Starts `mvcap run` with replay cameras (`replay://mock/paper/<i>`, frames held in memory) and `[qtm_rt]`, one
WebSocket client and one `qtm-rt` 3.1.0 client streaming every frame's 3D and 6D (`bench.live.QtmClient`), and
prints, over the window: frame set complete → qtm-rt received (p50/p99), the same for the WebSocket client, the
latency the QTM stream adds over the WebSocket, the frames the WebSocket got that qtm-rt did not, and the CPU
time the server spent packing and writing a frame. `mvcap bench` measures the same in its `qtm_rt` run (240 fps,
8 replay cameras).

The added latency is taken per frame in one client process: qtm-rt's receipt − the receipt of a WebSocket
client on the same event loop (the paired client). On this 2-core machine the server keeps both cores busy at
240 fps, so a client process waits for a core now and then; in one process that wait delays both receipts alike
and the difference is what the server's QTM path adds. The same difference against the bench's own WebSocket
client, in another process, is reported beside it (`added_over_separate_ws_ms`): it adds the two processes'
scheduling.

`--client PORT [--ws URL]` is the qtm-rt client as `bench.live.QtmClient` runs it, in a process of its own: it
connects to 127.0.0.1:PORT (and, with `--ws`, the paired WebSocket client to URL), streams every frame's 3D and
6D, prints `ready` (or `error <why>`), keeps (frame number, monotonic ns at `on_packet`, or when `websockets`
handed a message over) until a line or EOF on stdin, then stops streaming and prints one JSON line: `frames`,
`total`, `cpu_ns` (its process CPU time while streaming), `ws_frames`.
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


async def _ws_reader(url: str, frames: list[tuple[int, int]], opened: asyncio.Event) -> None:
    """The paired WebSocket client: (frame number, monotonic ns when `websockets` handed the message over)."""
    from websockets.asyncio.client import connect

    async with connect(url, max_size=None, open_timeout=10) as ws:
        opened.set()
        async for msg in ws:
            now_ns = time.monotonic_ns()
            frames.append((int(json.loads(msg).get("frame", -1)), now_ns))


async def _client_session(port: int, ws_url: str | None = None) -> dict[str, Any]:
    import qtm_rt

    frames: list[tuple[int, int]] = []
    ws_frames: list[tuple[int, int]] = []
    ws_task: asyncio.Task[None] | None = None
    if ws_url is not None:  # in this loop: a scheduling delay of this process holds both receipts alike
        opened = asyncio.Event()
        ws_task = asyncio.create_task(_ws_reader(ws_url, ws_frames, opened))
        waiter = asyncio.create_task(opened.wait())
        await asyncio.wait([ws_task, waiter], timeout=15, return_when=asyncio.FIRST_COMPLETED)
        waiter.cancel()
        if ws_task.done():
            ws_task.result()  # raises why it could not connect
        elif not opened.is_set():
            raise ConnectionError(f"the paired WebSocket client could not connect to {ws_url}")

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
    if ws_task is not None:
        ws_task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await ws_task
    return {"frames": frames, "total": total, "cpu_ns": cpu_ns, "ws_frames": ws_frames}


def client_main(port: int, ws_url: str | None = None) -> int:
    try:
        result = asyncio.run(_client_session(port, ws_url))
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
    p.add_argument("--ws", metavar="URL", help="with --client: a paired WebSocket client on URL in its loop")
    args = p.parse_args()
    if args.client is not None:
        return client_main(args.client, args.ws)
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
