"""The trigger box driver against the emulated firmware on a real pty, and the parser on `loop://`."""

from __future__ import annotations

import itertools
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import serial

from drivers.base import TriggerBox, TriggerPulse
from drivers.config import TriggerBoxConfig
from drivers.registry import open_trigger_box
from drivers.trigger import FreeRunTrigger, SerialTriggerBox
from drivers.trigger_emulator import TriggerEmulator
from mvcap.errors import ConfigError, DeviceNotFoundError, DeviceTimeoutError, DriverError


def _collect(box: SerialTriggerBox | FreeRunTrigger, seconds: float) -> list[TriggerPulse]:
    pulses: list[TriggerPulse] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        p = box.read_pulse(timeout_s=0.5)
        if p is not None:
            pulses.append(p)
    return pulses


def _wait_for(cond: object, seconds: float = 3.0) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if callable(cond) and cond():
            return True
        time.sleep(0.02)
    return False


@pytest.fixture
def emulator(tmp_path: Path) -> Iterator[TriggerEmulator]:
    emu = TriggerEmulator(link_path=tmp_path / "ttyMVCAP0")
    emu.start()
    yield emu
    emu.stop()


@pytest.fixture
def box(emulator: TriggerEmulator) -> Iterator[SerialTriggerBox]:
    b = open_trigger_box(emulator.port, {"reconnect_initial_s": 0.05, "reconnect_max_s": 0.2})
    assert isinstance(b, SerialTriggerBox)
    yield b
    b.close()


def test_box_reports_version_and_status(box: SerialTriggerBox) -> None:
    assert isinstance(box, TriggerBox)
    assert box.version() == "mvcap-syncbox 1.2.0 proto 1"
    fields = box.box_status()
    assert fields["running"] == "0"
    st = box.status()
    assert st["connected"] is True
    assert st["synchronised"] is False
    assert "not started" in st["reason"]
    assert st["firmware"].startswith("mvcap-syncbox")


def test_240_hz_for_one_second_gives_contiguous_monotonic_pulses(box: SerialTriggerBox) -> None:
    box.start(240.0)
    pulses = _collect(box, 1.0)
    box.stop()
    assert 150 <= len(pulses) <= 300
    seqs = [p.seq for p in pulses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert seqs[0] == 0
    t_box = [p.t_box_us for p in pulses]
    assert all(b > a for a, b in itertools.pairwise(t_box))
    # The box clock advances by the pulse period (the emulator stamps the scheduled time).
    assert all(abs((b - a) - 1e6 / 240) <= 1 for a, b in itertools.pairwise(t_box))
    t_host = [p.t_host_ns for p in pulses]
    assert all(b >= a for a, b in itertools.pairwise(t_host))
    st = box.status()
    assert st["missed_pulses"] == 0
    assert st["garbage_lines"] == 0
    assert st["running"] is False


def test_synchronised_while_pulses_arrive(box: SerialTriggerBox) -> None:
    box.start(240.0)
    assert box.read_pulse(1.0) is not None
    st = box.status()
    assert st["synchronised"] is True
    assert st["reason"] == ""
    assert st["rate_hz"] == 240.0


def test_bad_commands_are_rejected_with_the_box_error(box: SerialTriggerBox) -> None:
    with pytest.raises(DriverError, match=r"rejected 'START 5000'.*ERR 3"):
        box._command("START 5000")
    with pytest.raises(DriverError, match="ERR 1 unknown command"):
        box._command("FIRE")
    with pytest.raises(DriverError, match="out of range"):
        box.start(0.0)
    assert box.status()["box_errors"] == 2


def test_garbage_is_counted_and_the_stream_resumes(box: SerialTriggerBox, emulator: TriggerEmulator) -> None:
    box.start(240.0)
    assert box.read_pulse(1.0) is not None
    for _ in range(3):
        emulator.inject_garbage(b"\x00\xff\xfe noise\n")
    emulator.inject_garbage(b"T 12 x\n")  # looks like a pulse, is not one
    assert _wait_for(lambda: box.status()["garbage_lines"] >= 4)
    after = _collect(box, 0.3)
    assert len(after) > 20
    assert box.status()["synchronised"] is True
    assert box.version().startswith("mvcap-syncbox")  # commands still work


def test_garbage_every_n_pulses(tmp_path: Path) -> None:
    with TriggerEmulator(garbage_every=10) as emu:
        box = open_trigger_box(emu.port)
        assert isinstance(box, SerialTriggerBox)
        box.start(500.0)
        pulses = _collect(box, 0.3)
        box.close()
    assert len(pulses) > 50
    assert box.status()["garbage_lines"] >= len(pulses) // 10 - 1
    seqs = [p.seq for p in pulses]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_sequence_gap_is_reported(box: SerialTriggerBox, emulator: TriggerEmulator) -> None:
    box.start(240.0)
    first = box.read_pulse(1.0)
    assert first is not None
    emulator.skip_sequence(7)
    assert _wait_for(lambda: box.status()["seq_gaps"] == 1)
    st = box.status()
    assert st["missed_pulses"] == 7
    gap = st["last_gap"]
    assert gap["got"] - gap["expected"] == 7


def test_box_that_stops_responding_is_reported(box: SerialTriggerBox, emulator: TriggerEmulator) -> None:
    box.start(240.0)
    assert box.read_pulse(1.0) is not None
    emulator.set_responding(False)
    assert _wait_for(lambda: not box.status()["synchronised"])
    assert "no pulse" in box.status()["reason"]
    with pytest.raises(DeviceTimeoutError, match="did not answer"):
        box.version()
    emulator.set_responding(True)
    assert _wait_for(lambda: box.status()["synchronised"])


def test_unplug_is_reported_and_the_box_reconnects(
    box: SerialTriggerBox, emulator: TriggerEmulator, tmp_path: Path
) -> None:
    box.start(240.0)
    assert box.read_pulse(1.0) is not None
    emulator.unplug()
    assert _wait_for(lambda: not box.status()["connected"])
    st = box.status()
    assert st["synchronised"] is False
    assert "disconnected" in st["reason"]
    assert st["disconnects"] == 1
    with pytest.raises(DriverError, match="disconnected"):
        box.version()
    # Plug a new box in at the same path: the driver reconnects and restarts the pulse train by itself.
    with TriggerEmulator(link_path=emulator.link_path):
        assert _wait_for(lambda: box.status()["synchronised"], seconds=5.0)
        while box.read_pulse(0.0) is not None:
            pass
        resumed = _collect(box, 0.2)
        assert len(resumed) > 10
        assert box.status()["reconnects"] == 1
        assert box.version().startswith("mvcap-syncbox")
        box.close()


def test_missing_port_gives_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(DeviceNotFoundError, match="list-devices"):
        open_trigger_box(str(tmp_path / "no-such-tty"))


def test_silent_port_fails_to_open_and_rolls_back() -> None:
    # loop:// echoes our own command back: no OK reply, so the handshake times out and the port is closed.
    with pytest.raises(DeviceTimeoutError, match="VERSION"):
        open_trigger_box("loop://", {"command_timeout_s": 0.2})


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ConfigError, match="queue_size"):
        open_trigger_box("loop://", {"queue_size": 0})
    with pytest.raises(ConfigError, match="bogus"):
        open_trigger_box("loop://", {"bogus": 1})


def _loop_box(queue_size: int = 1024) -> tuple[SerialTriggerBox, object]:
    port = serial.serial_for_url("loop://", timeout=0.05)
    box = SerialTriggerBox(port, TriggerBoxConfig(url="loop://", queue_size=queue_size))
    return box, port


def test_parser_on_loop_port_counts_gaps_restarts_and_time_going_backwards() -> None:
    box, port = _loop_box()
    try:
        port.write(b"T 0 100\nT 1 200\nT 4 500\nT 5 450\nT 0 10\nT 1 20\nnot a line\n")  # type: ignore[attr-defined]
        assert _wait_for(lambda: box.status()["garbage_lines"] == 1)
        st = box.status()
        assert st["seq_gaps"] == 1 and st["missed_pulses"] == 2
        assert st["time_backwards"] == 1  # seq 5 at t=450 < 500: dropped
        assert st["seq_restarts"] == 1
        seqs = [p.seq for p in iter(lambda: box.read_pulse(0.05), None)]
        assert seqs == [0, 1, 4, 0, 1]
    finally:
        box.close()


def test_full_pulse_queue_drops_the_oldest_and_counts() -> None:
    box, port = _loop_box(queue_size=4)
    try:
        port.write(b"".join(b"T %d %d\n" % (i, 100 * (i + 1)) for i in range(10)))  # type: ignore[attr-defined]
        assert _wait_for(lambda: box.status()["pulses"] == 10)
        assert box.status()["dropped_pulses"] == 6
        assert [p.seq for p in iter(lambda: box.read_pulse(0.05), None)] == [6, 7, 8, 9]
    finally:
        box.close()


def test_free_run_says_it_is_not_synchronised() -> None:
    trig = open_trigger_box(None, {"rate_hz": 500.0})
    assert isinstance(trig, FreeRunTrigger)
    assert isinstance(trig, TriggerBox)
    assert trig.read_pulse(0.01) is None  # not started
    trig.start(500.0)
    pulses = _collect(trig, 0.1)
    trig.close()
    assert [p.seq for p in pulses] == list(range(len(pulses)))
    assert all(b.t_box_us > a.t_box_us for a, b in itertools.pairwise(pulses))
    st = trig.status()
    assert st["synchronised"] is False
    assert "not hardware-synchronised" in st["reason"]
