"""`mvcap bench`: measure the appliance's speed on this machine; write DIR/bench.json and DIR/bench.md.

Runs, in one process plus `mvcap run` subprocesses: offline throughput per stage and per fusion mode, live
latency at 120 and 240 fps over a real WebSocket, the scaling sweep, the peers (aniposelib, a plain frame
copy, the fusion modes against each other) and the memory run, then prints a short summary with the machine.
The work is in the checkout's `bench` package (`bench.run`), which is not installed with the wheel: this
command finds it beside `cli/` in a source checkout (an editable install), else says that it needs one.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from mvcap.errors import ConfigError

NAME = "bench"
HELP = "measure throughput, live latency, scaling, peers and memory; write DIR/bench.json and DIR/bench.md"
DESCRIPTION = (
    "Measure mvcap on this machine: offline frame sets/s (detection, subsystems + fusion, whole path, per fusion "
    "mode), live latency at 120 and 240 fps against a real `mvcap run` subprocess, scaling with markers and "
    "cameras, peers, and RSS over a long live run. The full run takes ~25 min (10 of them the memory run); "
    "--quick takes about two minutes, --smoke a few seconds (CI). The aniposelib peer is optional: install it "
    "WITHOUT its dependencies, because it would pull opencv-contrib-python, which shadows opencv-python-headless: "
    "`pip install -e '.[bench]' && pip install --no-deps 'aniposelib>=0.8,<0.9'`. Without it the bench reports "
    "'peer skipped'. Needs a source checkout (the bench/ folder is not part of the installed package)."
)
CHECKOUT = Path(__file__).resolve().parents[2]  # cli/commands/bench.py → the checkout holding cli/ and bench/


def add_arguments(p: argparse.ArgumentParser) -> None:
    level = p.add_mutually_exclusive_group()
    level.add_argument("--quick", action="store_true", help="short runs (live 5 s, memory 0.1 min)")
    level.add_argument("--smoke", action="store_true", help="tiny runs for CI: checks it works, not speed")
    p.add_argument("--out", required=True, metavar="DIR", help="folder for bench.json and bench.md")
    p.add_argument(
        "--memory-minutes",
        type=float,
        metavar="M",
        help="length of the live RSS run at 120 fps (default 10, --quick 0.1; 0 skips it)",
    )
    p.add_argument(
        "--live-seconds", type=float, metavar="S", help="latency window per frame rate (default 60)"
    )
    p.add_argument("--no-live", action="store_true", help="skip the live runs (and the memory run)")
    p.add_argument("--modes", help="comma-separated fusion modes (default: every registered mode)")


def _find_bench() -> None:
    """Make the checkout's `bench` package importable, or say in one line that a checkout is needed."""
    if not (CHECKOUT / "bench" / "run.py").is_file():
        raise ConfigError(
            "mvcap bench needs a source checkout (its bench/ folder is not installed); "
            "run it from a clone installed with `pip install -e .`"
        )
    if str(CHECKOUT) not in sys.path:
        sys.path.insert(0, str(CHECKOUT))


def run(args: argparse.Namespace) -> int:
    _find_bench()
    from bench.run import BenchRequest, run_bench

    run_bench(
        BenchRequest(
            out=args.out,
            level="smoke" if args.smoke else "quick" if args.quick else "full",
            memory_minutes=args.memory_minutes,
            live_seconds=args.live_seconds,
            live=not args.no_live,
            modes=args.modes or "",
        )
    )
    return 0
