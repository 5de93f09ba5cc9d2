"""`mvcap bench`: measure the appliance's speed on this machine; write DIR/bench.json and DIR/bench.md.

Runs, in one process plus `mvcap run` subprocesses: offline throughput per stage and per fusion mode, live
latency at 120 and 240 fps over a real WebSocket, the scaling sweep, the peers (aniposelib, a plain frame
copy, the fusion modes against each other) and the memory run, then prints a short summary with the machine.
The work is in `appliance.benchmark` and `appliance.benchmark_live`.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path
from typing import Any

NAME = "bench"
HELP = "measure throughput, live latency, scaling, peers and memory; write DIR/bench.json and DIR/bench.md"
DESCRIPTION = (
    "Measure mvcap on this machine: offline frame sets/s (detection, subsystems + fusion, whole path, per fusion "
    "mode), live latency at 120 and 240 fps against a real `mvcap run` subprocess, scaling with markers and "
    "cameras, peers, and RSS over a long live run. The full run takes ~25 min (10 of them the memory run); "
    "--quick takes about two minutes, --smoke a few seconds (CI). The aniposelib peer is optional: install it "
    "WITHOUT its dependencies, because it would pull opencv-contrib-python, which shadows opencv-python-headless: "
    "`pip install -e '.[bench]' && pip install --no-deps 'aniposelib>=0.8,<0.9'`. Without it the bench reports "
    "'peer skipped'."
)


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


def _level(args: argparse.Namespace) -> Any:
    from dataclasses import replace

    from appliance.benchmark import LEVELS
    from mvcap.errors import ConfigError

    level = LEVELS["smoke" if args.smoke else "quick" if args.quick else "full"]
    if args.memory_minutes is not None:
        if args.memory_minutes < 0:
            raise ConfigError(f"--memory-minutes must be ≥ 0, got {args.memory_minutes}")
        level = replace(level, memory_minutes=args.memory_minutes)
    if args.live_seconds is not None:
        if args.live_seconds <= 0:
            raise ConfigError(f"--live-seconds must be > 0, got {args.live_seconds}")
        level = replace(level, live_s=args.live_seconds)
    return level


def _modes(args: argparse.Namespace) -> list[str]:
    from fusion.modes import mode_names
    from mvcap.errors import ConfigError

    known = mode_names()
    if not args.modes:
        return known
    modes = [m.strip() for m in args.modes.split(",") if m.strip()]
    unknown = [m for m in modes if m not in known]
    if unknown:
        raise ConfigError(
            f"--modes: unknown fusion mode(s) {', '.join(unknown)}; choose from {', '.join(known)}"
        )
    return modes


def _say(msg: str) -> None:
    print(f"[bench] {msg}", flush=True)  # noqa: T201 - progress of a long command


def _live(level: Any, work: Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    from appliance.benchmark_live import LiveBenchError, live_session

    live: dict[str, Any] = {}
    memory = None
    for fps in (120.0, 240.0):
        minutes = level.memory_minutes if fps == 120.0 else 0.0
        _say(
            f"live {fps:g} fps: {level.live_s:g} s window"
            + (f", then {minutes:g} min memory run" if minutes else "")
        )
        try:
            res = live_session(fps, level.live_s, level.live_warmup_s, work, minutes, level.memory_sample_s)
        except (LiveBenchError, OSError) as err:  # the server under test failed: a result, not a crash
            live[f"{fps:g}"] = {"error": f"{type(err).__name__}: {err}"}
            continue
        live[f"{fps:g}"] = res["live"]
        memory = res["memory"] or memory
    return live, memory


def run(args: argparse.Namespace) -> int:
    from appliance import benchmark as b

    level = _level(args)
    modes = _modes(args)
    out_dir = Path(args.out)
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")  # report header only; never used for timing
    command = (
        "mvcap bench "
        + ("--smoke " if args.smoke else "--quick " if args.quick else "")
        + f"--out {args.out}"
    )
    machine = b.machine_info()
    _say(b.describe_machine(machine))
    _say(f"offline: rendering and detecting the walk scene (modes: {', '.join(modes)})")
    data = b.prepare_offline(level)
    offline = b.bench_offline(data, level, modes)
    profile_mode = "nview" if "nview" in modes else modes[0]  # the default mode: the one that matters most
    profile = b.profile_fusion(data, profile_mode)
    fusion_only = {m: v["subsystems_fusion_from_2d"] for m, v in offline["modes"].items()}
    del data
    _say("scaling: 25/100/200 markers, 8/16/32 cameras")
    scaling = b.bench_scaling(level)
    _say("peers: aniposelib, memory floor, modes")
    peers = b.bench_peers(offline, level)
    if args.no_live:
        live: dict[str, Any] = {"skipped": {"error": "skipped (--no-live)"}}
        memory = None
    else:
        with tempfile.TemporaryDirectory(prefix="mvcap-bench-") as tmp:
            live, memory = _live(level, Path(tmp))
    result: dict[str, Any] = {
        "schema_version": 1,
        "command": command,
        "level": level.name,
        "settings": b.level_dict(level),
        "started": started,
        "machine": machine,
        "offline_framesets_per_s": {m: v["whole"] for m, v in offline["modes"].items()},
        "fusion_only_framesets_per_s": fusion_only,
        "offline": offline,
        "live": live,
        "memory": memory,
        "scaling": scaling,
        "peers": peers,
        "profile_fusion": profile,
        "profile_mode": profile_mode,
        "load_average_end": b.load_average(),
    }
    result["targets"] = b.targets(result)
    j, md = b.write_reports(result, out_dir)
    for row in result["targets"]:
        _say(f"{row['figure']}: {row['measured']} [target {row['target']}: {row['verdict']}]")
    _say(f"load average now {result['load_average_end']}; wrote {j} and {md}")
    return 0
