"""The `mvcap` console command: parses arguments, dispatches to `cli.commands.*`, reports errors.

An `MvcapError` (bad argument, bad file, device failure) is printed as one line naming the thing and what is
wrong, with exit code 2 and no traceback. Anything else is a bug and keeps its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys
from collections.abc import Sequence
from types import ModuleType
from typing import NoReturn

from cli.commands import COMMAND_MODULES
from mvcap import __version__
from mvcap.errors import MvcapError

log = logging.getLogger(__name__)


def _load_commands() -> list[ModuleType]:
    mods = []
    for name in COMMAND_MODULES:
        try:
            mods.append(importlib.import_module(f"cli.commands.{name}"))
        except ModuleNotFoundError as err:
            if err.name != f"cli.commands.{name}":
                raise
    return mods


class _Parser(argparse.ArgumentParser):
    """A usage error is one line too (not the usage block), exit 2; sub-command parsers inherit this class."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see `{self.prog} --help`)\n")


def build_parser() -> tuple[argparse.ArgumentParser, dict[str, ModuleType]]:
    parser = _Parser(
        prog="mvcap",
        description="mvcap: optical motion capture. Cameras → markers → binocular subsystems → fusion → MCAP, REST, WebSocket.",
    )
    parser.add_argument("--version", action="version", version=f"mvcap {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    commands: dict[str, ModuleType] = {}
    for mod in _load_commands():
        p = sub.add_parser(mod.NAME, help=mod.HELP, description=getattr(mod, "DESCRIPTION", mod.HELP))
        mod.add_arguments(p)
        commands[mod.NAME] = mod
    return parser, commands


def main(argv: Sequence[str] | None = None) -> int:
    parser, commands = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING - 10 * min(int(args.verbose), 2)
    logging.basicConfig(
        level=min(level, logging.INFO) if args.command in ("run", "node") else level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    if not args.command:
        parser.print_help()
        return 0
    try:
        code = commands[args.command].run(args)
    except MvcapError as err:
        print(f"mvcap {args.command}: error: {err}", file=sys.stderr)  # noqa: T201 - the CLI's own output
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `mvcap list-devices | head`: the reader left; point stdout at /dev/null so the exit flush is quiet.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 141
    return int(code or 0)


if __name__ == "__main__":
    sys.exit(main())
