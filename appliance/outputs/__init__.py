"""Outputs to the tools studios already run, each fed by the live bus (`appliance.bus`).

`qtm_rt` (the Qualisys real-time protocol server: TCP, UDP discovery and the UDP stream; its wire format in
`qtm_rt_wire`), `osc` (one OSC bundle per frame over UDP) and `foxglove` (Foxglove's well-known schemas, in
takes and on a live Foxglove WebSocket). OSC and Foxglove read their own bounded drop-oldest subscription on a
thread of their own; the QTM RT server writes each frame in the bus's fan-out (`LiveService.listen`),
non-blocking, into a bounded buffer per client. So a slow output or a slow client loses frames (counted) but
never slows the pipeline. NOT here: building or choosing them
(`appliance.compose`), their settings (`appliance.config`), the REST API and mvcap's own WebSocket (`web`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import TYPE_CHECKING, Protocol

if TYPE_CHECKING:
    from appliance.capture_service import CaptureService
    from appliance.config import AppConfig
    from appliance.live_service import LiveService
    from appliance.pipeline import Pipeline
    from appliance.take_service import TakeService
    from appliance.tracking_setup import ActiveSetup
    from fusion.rigid import RigidBodyDefinition


class Output(Protocol):
    """An output's lifecycle: `start()` binds and starts its thread (raising if it cannot), `close()` stops it."""

    def start(self) -> None: ...

    def close(self) -> None: ...


def build_outputs(
    config: AppConfig,
    *,
    live: LiveService,
    pipeline: Pipeline,
    capture: CaptureService,
    takes: TakeService,
    setup: ActiveSetup,
    bodies: Callable[[], Sequence[RigidBodyDefinition]] = tuple,
) -> list[Output]:
    """The outputs the config's `[qtm_rt]`, `[osc]` and `[foxglove]` sections turn on (none by default)."""
    outputs: list[Output] = []
    token = config.server.token.get_secret_value() if config.server.token is not None else None
    if config.qtm_rt is not None:
        from appliance.outputs.qtm_rt import QtmRtServer, measurement_info

        outputs.append(
            QtmRtServer(
                config.qtm_rt,
                config.server.host,
                listen=live.listen,
                latest=lambda: pipeline.latest,
                info=lambda: measurement_info(setup.current, config.capture.fps_hz, bodies()),
                rig=lambda: setup.current.rig,
                capture=capture,
                takes=takes,
                token=token,
            )
        )
    if config.osc is not None:
        from appliance.outputs.osc import OscOutput

        outputs.append(OscOutput(config.osc, live.subscribe))
    if config.foxglove is not None:
        from appliance.outputs.foxglove import FoxgloveLive

        outputs.append(
            FoxgloveLive(config.foxglove, config.server.host, live.subscribe, lambda: setup.current)
        )
    return outputs
