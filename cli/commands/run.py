"""`mvcap run`: the live appliance — cameras, fusion, recording, REST + WebSocket API and the page at /.

Reads the settings once (the file given, else the embedded default: 8 mock cameras, paper rig, walk scene),
starts the services and serves them with uvicorn; prints the URL once the socket listens. SIGTERM/SIGINT
finalise the take being recorded before exiting. Under systemd, READY=1 follows the cameras' opening.
"""

from __future__ import annotations

import argparse
import gc
import logging
import sys
from typing import Any

NAME = "run"
HELP = "run the live appliance (cameras, fusion, recording, REST/WebSocket API, web page)"

log = logging.getLogger(__name__)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE", help="TOML config file (default: the embedded mock config)"
    )
    parser.add_argument("--host", help="address to listen on (overrides [server] host)")
    parser.add_argument("--port", type=int, help="TCP port (overrides [server] port)")


def _check_port_free(host: str, port: int) -> None:
    """Refuse a port another program listens on now, before the cameras open (uvicorn would fail after)."""
    import socket

    from mvcap.errors import ConfigError

    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    with socket.socket(family, socket.SOCK_STREAM) as sock:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as uvicorn binds
        try:
            sock.bind((host, port))
        except OSError as err:
            raise ConfigError(
                f"server: cannot listen on {host}:{port} ({err.strerror or err}); is another mvcap running? "
                "Choose another --port or [server] port"
            ) from err


def _runs_local_nodes(data: dict[str, Any]) -> bool:
    """Whether config TOML data runs the cameras in capture-node processes on pipes on this host (the fork
    server's nodes): `capture.workers`, `capture.transport` and `[cluster]` as `AppConfig` reads them."""
    cap = data.get("capture", {})
    if not isinstance(cap, dict) or "cluster" in data:
        return False
    return bool(cap.get("workers", "process") == "process" and cap.get("transport", "pipe") == "pipe")


def _prestart_node_server(config_file: str | None) -> None:
    """Start the capture nodes' fork server at once, read from the file's raw TOML (tomllib only), so that it
    loads their modules while this process imports the config's validation (~0.3 s of CPU off the way to the
    first fused frame set). A file that cannot be read starts nothing here: `load_config` says what is wrong."""
    import tomllib
    from importlib import resources
    from pathlib import Path

    try:
        if config_file is None:  # the embedded default, appliance.config's DEFAULT_CONFIG_NAME
            text = resources.files("appliance").joinpath("default.toml").read_text(encoding="utf-8")
        else:
            text = Path(config_file).read_text(encoding="utf-8")
        data = tomllib.loads(text)
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError):
        return
    if _runs_local_nodes(data):
        from appliance import node_server

        node_server.prestart()


def run(args: argparse.Namespace) -> int:
    _prestart_node_server(args.config)  # the fork server loads the nodes' modules while this process imports
    from appliance.config import default_config, load_config
    from mvcap.errors import ConfigError

    config = load_config(args.config) if args.config else default_config()
    config = config.with_server(args.host, args.port)
    source = args.config or "embedded default config"
    cap = config.capture
    if cap.workers == "process" and cap.transport == "pipe" and config.cluster is None:
        from appliance import node_server

        node_server.prestart()  # a no-op once started above (else the raw TOML could not be read there)
    from appliance.compose import build_appliance
    from appliance.takes import TakeStore

    try:
        # A busy port, a recordings folder that cannot be made or a rig the fusion refuses is the config's fault:
        # say so in one line before any camera or the server starts (and before the folder is made).
        _check_port_free(config.server.host, config.server.port)
        TakeStore(config.recording.resolved_folder()).ensure()
        sys.setswitchinterval(config.capture.gil_switch_interval_us / 1e6)
        appliance = build_appliance(config)
    except ConfigError as err:
        raise ConfigError(f"{source}: {err}") from err
    appliance.start_in_background()  # the cameras open while the web server is imported; the lifespan waits for it
    from web.server import serve

    def announce(url: str) -> None:
        print(f"mvcap: serving {len(config.cameras)} cameras on {url}", flush=True)  # noqa: T201 - the URL is the command's output
        # What start-up made lives as long as the process: a full collection no longer walks it (12-110 ms with
        # the GIL held, measured in a cluster centre: every thread, frame sets too, stalls that long).
        gc.freeze()

    try:
        served = serve(appliance, announce)
    finally:
        appliance.close()  # a no-op once the lifespan closed it; else (no server) it stops the cameras started above
    if not served:
        return 1
    sys.stdout.flush()
    return 0
