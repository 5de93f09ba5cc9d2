"""`mvcap node`: a capture node — this host's cameras and blob detection, published to the fusion centre.

Reads the config once (an ordinary mvcap config with a `[cluster]` section; the node is `--name` or
`[cluster] node`), runs until SIGTERM or SIGINT, and prints one line once its cameras tried to open. Under
systemd, READY=1 follows that line (systemd/mvcap-node.service). See docs/deployment.md.
"""

from __future__ import annotations

import argparse

NAME = "node"
HELP = "run a capture node: this host's cameras and detection, published to the fusion centre over Zenoh"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--config", metavar="FILE", required=True, help="TOML config file with a [cluster] section"
    )
    parser.add_argument("--name", help="which node of [cluster] nodes this is (overrides [cluster] node)")


def run(args: argparse.Namespace) -> int:
    import signal
    import sys
    import threading

    from appliance import sdnotify
    from appliance.cluster.node import node_name, run_node
    from appliance.config import load_config
    from mvcap.errors import ConfigError

    config = load_config(args.config)
    try:
        name = node_name(config, args.name)
    except ConfigError as err:
        raise ConfigError(f"{args.config}: {err}") from err
    sys.setswitchinterval(config.capture.gil_switch_interval_us / 1e6)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    n = len(config.cluster.node_named(name).cameras) if config.cluster else 0

    def ready(connected: int) -> None:
        print(f"mvcap: node {name} running {connected}/{n} cameras", flush=True)  # noqa: T201 - the command's output
        sdnotify.notify(f"READY=1\nSTATUS={connected}/{n} cameras connected")

    run_node(config, name, stop, ready)
    sdnotify.notify("STOPPING=1")
    return 0
