"""`mvcap check-config FILE`: validate a config file and say what it would run."""

from __future__ import annotations

import argparse

NAME = "check-config"
HELP = "validate a TOML config file (names the file, the field and the problem)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", metavar="FILE", help="TOML config file")
    parser.add_argument(
        "--rig", action="store_true", help="also load the rig and scene it names and build the fusion tracker"
    )


def run(args: argparse.Namespace) -> int:
    from appliance.config import load_config

    config = load_config(args.file)
    trigger = f"trigger {config.trigger.url}" if config.trigger else "free-run (no trigger box)"
    lines = [
        f"{args.file}: OK (schema_version {config.schema_version})",
        f"  {len(config.cameras)} cameras at {config.capture.fps_hz:g} Hz, {trigger}",
        f"  rig {config.rig}, scene {config.scene}, fusion mode {config.fusion.mode}",
        f"  recordings in {config.recording.resolved_folder()}",
        f"  serving on {config.server.host}:{config.server.port}"
        + (" with a token" if config.server.token else " without a token"),
    ]
    if args.rig:
        from appliance.compose import default_tracker
        from appliance.tracking_setup import build_setup
        from mvcap.errors import ConfigError

        try:
            setup = build_setup(config)
            # the tracker `mvcap run` builds: a rig it refuses is refused here too, in the same words
            default_tracker(config, setup)
        except ConfigError as err:
            raise ConfigError(f"{args.file}: {err}") from err
        lines.append(f"  rig {setup.rig.name}: {len(setup.rig.cameras)} cameras, {len(setup.labels)} markers")
    print("\n".join(lines))  # noqa: T201 - the command's output
    return 0
