"""`mvcap run`: the live appliance — cameras, fusion, recording, REST + WebSocket API and the page at /.

Reads the settings once (the file given, else the embedded default: 8 mock cameras, paper rig, walk scene),
starts the services and serves them with uvicorn; prints the URL once the socket listens. SIGTERM/SIGINT
finalise the take being recorded before exiting. Under systemd, READY=1 follows the cameras' opening.
"""

from __future__ import annotations

import argparse
import logging
import sys

NAME = "run"
HELP = "run the live appliance (cameras, fusion, recording, REST/WebSocket API, web page)"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE", help="TOML config file (default: the embedded mock config)"
    )
    parser.add_argument("--host", help="address to listen on (overrides [server] host)")
    parser.add_argument("--port", type=int, help="TCP port (overrides [server] port)")


def run(args: argparse.Namespace) -> int:
    import asyncio

    import uvicorn

    from appliance.config import default_config, load_config
    from appliance.services import Services
    from web.app import create_app

    config = load_config(args.config) if args.config else default_config()
    config = config.with_server(args.host, args.port)
    sys.setswitchinterval(config.capture.gil_switch_interval_us / 1e6)
    services = Services(config)
    app = create_app(services)
    server = uvicorn.Server(
        uvicorn.Config(
            app, host=config.server.host, port=config.server.port, log_level="warning", access_log=False,
            lifespan="on", ws="websockets-sansio",
            ws_per_message_deflate=False,  # compressing every frame's JSON cost the event loop ~0.1 ms a message
        )
    )  # fmt: skip

    async def announce() -> None:
        while not server.started:
            if server.should_exit:
                return
            await asyncio.sleep(0.05)
        port = config.server.port
        for s in server.servers:
            for sock in s.sockets:
                port = sock.getsockname()[1]
        url = f"http://{config.server.host}:{port}/"
        print(f"mvcap: serving {len(config.cameras)} cameras on {url}", flush=True)  # noqa: T201 - the URL is the command's output

    async def main() -> None:
        task = asyncio.create_task(announce())
        await server.serve()
        task.cancel()

    asyncio.run(main())
    if not server.started:
        log.error("the server did not start (port %s in use?)", config.server.port)
        return 1
    sys.stdout.flush()
    return 0
