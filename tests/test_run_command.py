"""`mvcap run`'s start: the capture nodes' fork server starts from the raw TOML exactly when the validated
config runs capture-node processes on pipes on this host."""

from __future__ import annotations

import tomllib
from pathlib import Path

import pytest

from appliance.config import default_config_text, parse_config
from bench.cluster import cluster_config
from cli.commands.run import _runs_local_nodes

CAMERAS = '[[cameras]]\nurl = "mock://paper/0"\n[[cameras]]\nurl = "mock://paper/1"\n'


@pytest.mark.parametrize(
    "text",
    [
        default_config_text(),
        'rig = "paper"\n' + CAMERAS,
        'rig = "paper"\n[capture]\nworkers = "threads"\n' + CAMERAS,
        'rig = "paper"\n[capture]\nworkers = "process"\ntransport = "zenoh"\n' + CAMERAS,
        'rig = "paper"\n[capture]\nworkers = "process"\ntransport = "pipe"\n' + CAMERAS,
        cluster_config(
            nodes=2, cameras=2, endpoint="tcp/127.0.0.1:1", folder=Path("/nonexistent/recordings")
        ),
    ],
)
def test_the_fork_server_starts_early_exactly_when_the_config_runs_local_capture_nodes(text: str) -> None:
    data = tomllib.loads(text)
    config = parse_config(data)
    cap = config.capture
    assert _runs_local_nodes(data) == (
        cap.workers == "process" and cap.transport == "pipe" and config.cluster is None
    )
