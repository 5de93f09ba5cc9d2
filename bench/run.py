"""`mvcap bench` put together: offline figures, live runs, scaling, peers, memory; DIR/bench.json and bench.md.

Owns the order of the parts, checking the settings against the level, the progress lines (`[bench] ...` on
stdout) and the result's keys. NOT here: parsing the command line (`cli.commands.bench`), the measurements
themselves (`bench.offline`, `bench.live`).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from bench import offline as b
from bench.offline import LEVELS, BenchLevel
from mvcap.errors import ConfigError


@dataclass(frozen=True)
class BenchRequest:
    """What `mvcap bench` was asked for: the level (smoke, quick, full) and its overrides."""

    out: str  # folder for bench.json and bench.md, as given
    level: str = "full"
    memory_minutes: float | None = None
    live_seconds: float | None = None
    live: bool = True
    modes: str = ""  # comma-separated fusion modes; empty = every registered mode


def say(msg: str) -> None:
    print(f"[bench] {msg}", flush=True)


def resolve_level(req: BenchRequest) -> BenchLevel:
    """The level's run lengths with the request's overrides, checked."""
    level = LEVELS[req.level]
    if req.memory_minutes is not None:
        if req.memory_minutes < 0:
            raise ConfigError(f"--memory-minutes must be ≥ 0, got {req.memory_minutes}")
        level = replace(level, memory_minutes=req.memory_minutes)
    if req.live_seconds is not None:
        if req.live_seconds <= 0:
            raise ConfigError(f"--live-seconds must be > 0, got {req.live_seconds}")
        level = replace(level, live_s=req.live_seconds)
    return level


def resolve_modes(text: str) -> list[str]:
    """The fusion modes named (comma-separated), checked against the registry; all of them when empty."""
    from fusion.modes import mode_names

    known = mode_names()
    if not text:
        return known
    modes = [m.strip() for m in text.split(",") if m.strip()]
    unknown = [m for m in modes if m not in known]
    if unknown:
        raise ConfigError(
            f"--modes: unknown fusion mode(s) {', '.join(unknown)}; choose from {', '.join(known)}"
        )
    return modes


def _live(level: BenchLevel, work: Path) -> tuple[dict[str, Any], dict[str, Any] | None]:
    from bench.harness import ServerStartError
    from bench.live import LiveBenchError, live_session

    live: dict[str, Any] = {}
    memory = None
    for fps in (120.0, 240.0):
        minutes = level.memory_minutes if fps == 120.0 else 0.0
        say(
            f"live {fps:g} fps: {level.live_s:g} s window"
            + (f", then {minutes:g} min memory run" if minutes else "")
        )
        try:
            res = live_session(fps, level.live_s, level.live_warmup_s, work, minutes, level.memory_sample_s)
        except (LiveBenchError, ServerStartError, OSError) as err:  # the server under test failed: a result
            live[f"{fps:g}"] = {"error": f"{type(err).__name__}: {err}"}
            continue
        live[f"{fps:g}"] = res["live"]
        memory = res["memory"] or memory
    return live, memory


def run_bench(req: BenchRequest) -> tuple[Path, Path]:
    """Measure everything the request asks for; write and return (bench.json, bench.md)."""
    level = resolve_level(req)
    modes = resolve_modes(req.modes)
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")  # report header only; never used for timing
    flag = {"smoke": "--smoke ", "quick": "--quick "}.get(req.level, "")
    command = f"mvcap bench {flag}--out {req.out}"
    machine = b.machine_info()
    say(b.describe_machine(machine))
    say(f"offline: rendering and detecting the walk scene (modes: {', '.join(modes)})")
    data = b.prepare_offline(level)
    offline = b.bench_offline(data, level, modes)
    profile_mode = "nview" if "nview" in modes else modes[0]  # the default mode: the one that matters most
    profile = b.profile_fusion(data, profile_mode)
    fusion_only = {m: v["subsystems_fusion_from_2d"] for m, v in offline["modes"].items()}
    del data
    say("scaling: 25/100/200 markers, 8/16/32 cameras")
    scaling = b.bench_scaling(level)
    say("peers: aniposelib, memory floor, modes")
    peers = b.bench_peers(offline, level)
    if not req.live:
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
    j, md = b.write_reports(result, Path(req.out))
    for row in result["targets"]:
        say(f"{row['figure']}: {row['measured']} [target {row['target']}: {row['verdict']}]")
    say(f"load average now {result['load_average_end']}; wrote {j} and {md}")
    return j, md
