"""A Zenoh session for a capture node or the fusion centre, from the `[cluster]` config section.

Owns the translation of `ClusterConfig` into Zenoh's own config: peer mode (the centre listens on `endpoint`,
nodes connect to it and retry forever in the background, so either side may start or restart first) or client
mode (everyone connects to a zenohd router at `endpoint`); multicast scouting off unless asked for; a Zenoh
JSON5 file (TLS, access control) read first when `zenoh_config` names one. NOT here: what is sent.
"""

from __future__ import annotations

import json
import logging
from typing import Any, Literal

from appliance.config import ClusterConfig
from mvcap.errors import ConfigError

log = logging.getLogger(__name__)

Role = Literal["centre", "node"]
_RETRY = "{period_init_ms: 200, period_max_ms: 1000, period_increase_factor: 2}"
_SHM_THRESHOLD = "transport/shared_memory/transport_optimization/message_size_threshold"
_TRANSPORT: dict[str, tuple[Any, Any]] = {
    # A frame batch (8 cameras × 25 blobs: 15 kB) goes inline, not through a shared-memory buffer: the same
    # latency on one host, 30-70 µs less CPU per message at the sender (a bare publisher and subscriber on this
    # 2-core machine); larger messages (previews) still take shared memory where both ends share a host. Zenoh's
    # `lowlatency` transport is not used: it does not fragment, so a message over 64 KiB between hosts is lost.
    _SHM_THRESHOLD: (3072, 65536),
}


def zenoh_config(cluster: ClusterConfig, role: Role, node: str | None = None) -> Any:
    """The `zenoh.Config` of `role` for `cluster` (for a node: `node`'s own endpoint when it has one)."""
    import zenoh

    try:
        conf = zenoh.Config.from_file(cluster.zenoh_config) if cluster.zenoh_config else zenoh.Config()
    except zenoh.ZError as err:
        raise ConfigError(f"cluster.zenoh_config {cluster.zenoh_config!r}: {err}") from err
    listen: list[str] = []
    connect: list[str] = []
    if cluster.mode == "peer" and role == "centre":
        listen = [cluster.endpoint]
    else:
        own = cluster.node_named(node).endpoint if node is not None else None
        connect = [own or cluster.endpoint]
    settings = {
        "mode": json.dumps(cluster.mode),
        "scouting/multicast/enabled": json.dumps(cluster.multicast_scouting),
        "listen/endpoints": json.dumps(listen),
        "connect/endpoints": json.dumps(connect),
        # keep trying in the background: a node started before its centre (or a centre restarted) joins later
        "connect/timeout_ms": "-1",
        "connect/exit_on_failure": "false",
        "connect/retry": _RETRY,
    }
    for key, value in settings.items():
        try:
            conf.insert_json5(key, value)
        except zenoh.ZError as err:
            raise ConfigError(f"cluster: Zenoh refuses {key} = {value} ({err})") from err
    for key, (default, value) in _TRANSPORT.items():
        if json.loads(conf.get_json(key)) == default:  # Zenoh's default: not set by `zenoh_config`
            conf.insert_json5(key, json.dumps(value))
    return conf


def open_session(cluster: ClusterConfig, role: Role, node: str | None = None) -> Any:
    """An open `zenoh.Session`; `ConfigError` naming the endpoint when Zenoh cannot start (port in use, bad
    locator)."""
    import zenoh

    try:
        return zenoh.open(zenoh_config(cluster, role, node))
    except zenoh.ZError as err:
        raise ConfigError(
            f"cluster.endpoint {cluster.endpoint!r}: Zenoh cannot start the {role}: {err}"
        ) from err
