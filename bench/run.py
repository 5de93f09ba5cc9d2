"""`mvcap bench` put together: offline figures, live runs, scaling, peers, memory; DIR/bench.json and bench.md.

Owns the order of the parts (the live runs: rendering mock cameras at 120 and 240 fps, replay cameras at 240 fps
with 8 and 16 cameras, the overload run with the machine saturated by busy-loop processes), checking the settings
against the level, the progress lines (`[bench] ...` on stdout) and the result's keys. NOT here: parsing the command line (`cli.commands.bench`), the measurements
themselves (`bench.offline`, `bench.live`).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench import offline as b
from bench.offline import LEVELS, BenchLevel
from mvcap.errors import ConfigError

if TYPE_CHECKING:  # bench.live imports the WebSocket client: only when live runs are measured
    from bench.live import LiveSetup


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


OVERLOAD_HOGS = 2  # busy-loop processes, one per core of the 2-core reference machine
REPLAY_FPS = 240.0


@dataclass
class LiveResults:
    """The live part's results: `live` (one entry per run), the memory run, the overload run, start-up time."""

    live: dict[str, Any]
    memory: dict[str, Any] | None = None
    overload: dict[str, Any] | None = None
    startup_s: float | None = None


def _session(
    live: dict[str, Any],
    key: str,
    fps: float,
    level: BenchLevel,
    work: Path,
    setup: LiveSetup | None = None,
    minutes: float = 0.0,
) -> dict[str, Any] | None:
    """One `live_session`, its result stored under `live[key]` (an error entry if the server failed)."""
    from bench.harness import ServerStartError
    from bench.live import LiveBenchError, live_session

    try:
        res = live_session(
            fps, level.live_s, level.live_warmup_s, work, minutes, level.memory_sample_s, setup
        )
    except (LiveBenchError, ServerStartError, OSError) as err:  # the server under test failed: a result
        live[key] = {"error": f"{type(err).__name__}: {err}"}
        return None
    live[key] = res["live"]
    return res


def _live(level: BenchLevel, work: Path) -> LiveResults:
    from bench.live import LiveSetup, unit_nice
    from bench.offline import ring_rig
    from mvcap.rigfile import save_rig

    out = LiveResults({})
    for fps in (120.0, 240.0):  # the rendering mock cameras, as `mvcap run` runs by default
        minutes = level.memory_minutes if fps == 120.0 else 0.0
        say(
            f"live {fps:g} fps: {level.live_s:g} s window"
            + (f", then {minutes:g} min memory run" if minutes else "")
        )
        res = _session(out.live, f"{fps:g}", fps, level, work, minutes=minutes)
        if res is not None:
            out.memory = res["memory"] or out.memory
            if fps == 120.0:
                out.startup_s = res["live"].get("first_fused_s")
    rig16 = work / "ring16.json"
    save_rig(ring_rig(16), rig16)
    for n, rig in ((8, "paper"), (16, str(rig16))):
        key = f"replay_{REPLAY_FPS:g}_{n}cam"
        say(f"live replay {REPLAY_FPS:g} fps, {n} cameras ({level.replay_frames} frames each held in memory)")
        _session(
            out.live, key, REPLAY_FPS, level, work, LiveSetup(key, "replay", n, rig, level.replay_frames)
        )
    key = f"replay_{REPLAY_FPS:g}_8cam_qtm"  # its own run: the QTM clients' work stays out of the rows above
    say(f"live replay {REPLAY_FPS:g} fps, 8 cameras, with a qtm-rt client and its paired WebSocket client")
    setup = LiveSetup(key, "replay", 8, "paper", level.replay_frames, qtm_rt=True)
    _session(out.live, key, REPLAY_FPS, level, work, setup)
    out.overload = _overload(level, work, 0)
    nice = unit_nice()
    if nice:  # the service as installed: systemd/mvcap.service starts it at its Nice=
        out.overload["as_unit"] = _overload(level, work, nice)
    return out


def _overload(level: BenchLevel, work: Path, nice: int) -> dict[str, Any]:
    """The replay run at 240 fps with `OVERLOAD_HOGS` busy loops saturating the cores, `mvcap run` at `nice`."""
    from bench.live import LiveSetup, cpu_hogs

    how = f", the appliance at niceness {nice} (the systemd unit's Nice=)" if nice else ""
    say(f"overload: live replay {REPLAY_FPS:g} fps, 8 cameras, with {OVERLOAD_HOGS} busy-loop processes{how}")
    runs: dict[str, Any] = {}
    bound_s = (
        120.0 + level.live_warmup_s + level.live_s
    )  # start-up allowance + the window: the hogs end by then
    with cpu_hogs(OVERLOAD_HOGS, bound_s):
        setup = LiveSetup(f"overload{nice:+d}" if nice else "overload", "replay", 8, "paper", level.replay_frames,
                          nice=nice)  # fmt: skip
        res = _session(runs, "run", REPLAY_FPS, level, work, setup)
    run = runs["run"]
    period_ms = round(1e3 / REPLAY_FPS, 3)
    if res is None:
        return {"error": run["error"], "frame_period_ms": period_ms, "hogs": OVERLOAD_HOGS, "nice": nice}
    return {
        "p50_ms": run["p50_ms"],
        "p99_ms": run["p99_ms"],
        "frame_period_ms": period_ms,
        "dropped": run["dropped"],
        "stale": run["counters"].get("stale", 0),
        "fused_per_s": run["fused_per_s"],
        "hogs": OVERLOAD_HOGS,
        "nice": nice,
        "run": run,
    }


def _cluster(level: BenchLevel) -> dict[str, Any]:
    """The cluster scenario (`bench.cluster`): nodes and a centre as processes, in namespaces where possible."""
    from bench.cluster import run_cluster_bench
    from bench.harness import ServerStartError

    full = level.name == "full"
    window_s = 20.0 if full else 5.0  # ≥ the 5 s the status's transit p99 covers
    with tempfile.TemporaryDirectory(prefix="mvcap-bench-cluster-") as tmp:
        try:  # full: 4 nodes and the 60 s scale run (32 replay cameras, 120 fps); quick: 2 nodes, ≤ 20 s
            return run_cluster_bench(window_s, Path(tmp), say, 60.0 if full else None, 4 if full else 2)
        except (OSError, TimeoutError, RuntimeError, ServerStartError) as err:  # a result, not a crash
            return {"error": f"{type(err).__name__}: {err}"}


def _page(level: BenchLevel) -> dict[str, Any]:
    """The operator page at 240 fps input in headless Chromium (`bench.page_smoothness`); full level only: it
    takes ~40 s (two 10 s windows, start-up, the browser)."""
    if level.name != "full":
        return {"skipped": "full level only (~40 s)"}
    from bench.harness import ServerStartError
    from bench.page_smoothness import PageBenchError, measure

    say("page: the operator page in headless Chromium, 8 replay cameras at 240 fps")
    try:
        return measure()
    except (PageBenchError, ServerStartError, OSError, ImportError) as err:  # no browser here: a result
        return {"error": f"{type(err).__name__}: {err}"}


def _default_run_cpu(live: dict[str, Any], machine: dict[str, Any]) -> dict[str, Any] | None:
    """The live 120 fps run is the default `mvcap run` (`appliance/default.toml`: 8 mock cameras on `paper`,
    walk, 120 fps) with one WebSocket client: its CPU, from /proc over the window, as a share of all the cores,
    beside what its own status said (`GET /status` `cpu`)."""
    v = live.get("120") or {}
    if "server_cpu_percent" not in v:
        return None
    cores = int(machine.get("cores") or 1)
    node, main = float(v.get("node_cpu_percent") or 0.0), float(v["server_cpu_percent"])
    status = v.get("status_cpu") or {}
    return {
        "machine_percent": round((node + main) / cores, 1),
        "status_machine_percent": float(status.get("machine_percent", float("nan"))),
        "nodes_percent_of_a_core": node,
        "process_percent_of_a_core": main,
        "cores": cores,
    }


def _labelling(level: BenchLevel) -> dict[str, Any]:
    """Marker-set labelling + 4 rigid bodies per frame set, CPU ms (`bench.labelling`); ~2 s, every level."""
    from bench.labelling import run_labelling_bench

    say("labelling: a 41-marker subject labelled + 4 rigid bodies, CPU ms per frame set")
    return run_labelling_bench(120 if level.name == "smoke" else 570)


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
        lr = LiveResults({"skipped": {"error": "skipped (--no-live)"}})
    else:
        with tempfile.TemporaryDirectory(prefix="mvcap-bench-") as tmp:
            lr = _live(level, Path(tmp))
    cluster = (
        _cluster(level) if req.live and level.name != "smoke" else {"skipped": "smoke level or --no-live"}
    )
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
        "live": lr.live,
        "memory": lr.memory,
        "overload": lr.overload,
        "cluster": cluster,
        "page_smoothness": _page(level) if req.live else {"skipped": "--no-live"},
        "labelling": _labelling(level),
        "startup_s": lr.startup_s,
        "default_run_cpu_percent": _default_run_cpu(lr.live, machine),
        "detection_ms_per_frame": offline["detection_ms_per_frame"],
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
