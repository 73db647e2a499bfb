"""vimu send: what a python-can listener on the same bus sees, cyclic timing, DBC encoding, bad input."""
from __future__ import annotations

import os
import random
import signal
import statistics
import subprocess
import sys
import time
import uuid
from pathlib import Path

import can
import pytest

from vimu.firmware_sim.bus import udp_port
from vimu.firmware_sim.frames import Frames
from vimu.tools import cli

REPO = Path(__file__).resolve().parents[1]


def _channel() -> str:
    return f"vimu-send-{uuid.uuid4().hex[:8]}"


def _send(*argv: str) -> tuple[int, list[can.Message]]:
    ch = _channel()
    with can.Bus(interface="virtual", channel=ch) as rx:
        rc = cli.main(["send", "-i", "virtual", "-c", ch, *argv])
        got = []
        while (m := rx.recv(timeout=0.1)) is not None:
            got.append(m)
    return rc, got


@pytest.mark.parametrize("text,arb,ext,remote,dlc,data", [
    ("0E5#0102", 0x0E5, False, False, 2, b"\x01\x02"),
    ("0E5#01.02.03", 0x0E5, False, False, 3, b"\x01\x02\x03"),
    ("7FF#", 0x7FF, False, False, 0, b""),
    ("100#0011223344556677", 0x100, False, False, 8, bytes.fromhex("0011223344556677")),
    ("12345678#DEADBEEF", 0x12345678, True, False, 4, bytes.fromhex("DEADBEEF")),
    ("000000E5#01", 0x0E5, True, False, 1, b"\x01"),
    ("123#R", 0x123, False, True, 0, b""),
    ("123#R4", 0x123, False, True, 4, b""),
    ("1FFFFFFF#R8", 0x1FFFFFFF, True, True, 8, b""),
])
def test_raw_frames(text: str, arb: int, ext: bool, remote: bool, dlc: int, data: bytes,
                    capsys: pytest.CaptureFixture[str]) -> None:
    rc, got = _send(text)
    assert rc == 0
    assert len(got) == 1
    m = got[0]
    assert (m.arbitration_id, m.is_extended_id, m.is_remote_frame, m.dlc) == (arb, ext, remote, dlc)
    if not remote:
        assert bytes(m.data) == data
    io = capsys.readouterr()
    assert "vimu send: bus virtual channel" in io.err
    assert len(io.out.splitlines()) == 1 and (f"{arb:08X}" if ext else f"{arb:03X}") in io.out


def test_count_without_period_back_to_back() -> None:
    rc, got = _send("0E5#AA", "--count", "5")
    assert rc == 0 and len(got) == 5 and all(bytes(m.data) == b"\xAA" for m in got)


@pytest.mark.parametrize("period_ms", [10.0, 25.0])
def test_cyclic_count_and_period(period_ms: float) -> None:
    rc, got = _send("101#0102", "--period", str(period_ms), "--count", "20")
    assert rc == 0 and len(got) == 20
    gaps = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert statistics.median(gaps) == pytest.approx(period_ms / 1000, abs=0.002)
    # absolute deadlines: no accumulated drift
    assert got[-1].timestamp - got[0].timestamp == pytest.approx(19 * period_ms / 1000, abs=0.015)


def test_dbc_send_decodes_back() -> None:
    rc, got = _send("IMU_Config", "Command=Unlock", "Response=0", "Write=0", "ErrorCode=0", "UnlockKey=0x554D4956")
    assert rc == 0 and len(got) == 1
    assert got[0].arbitration_id == 0x0E5 and not got[0].is_extended_id
    assert bytes(got[0].data) == bytes([1, 0, 0, 0, 0x56, 0x49, 0x4D, 0x55])
    d = Frames().decode(got[0], decode_choices=False)
    assert d is not None and d.name == "IMU_Config"
    assert d.signals["Command"] == 1 and d.signals["UnlockKey"] == 0x554D4956


def test_dbc_send_defaults_choices_and_base_id() -> None:
    rc, got = _send("IMU_Angles", "Roll=12.5", "Pitch=-3", "AngleFilter=ekf-gps", "--base-id", "0x200")
    assert rc == 0 and len(got) == 1 and got[0].arbitration_id == 0x202
    d = Frames(0x200).decode(got[0], decode_choices=False)
    assert d is not None
    assert d.signals["Roll"] == pytest.approx(12.5) and d.signals["Pitch"] == pytest.approx(-3.0)
    assert d.signals["AngleFilter"] == 1 and d.signals["Yaw"] == 0 and d.signals["AngleCounter"] == 0


def test_dbc_mux_group_defaults() -> None:
    rc, got = _send("IMU_Config", "Command=AccelCutoff", "Write=Write", "AccelCutoff=20.25Hz")
    assert rc == 0 and len(got) == 1
    d = Frames().decode(got[0])
    assert d is not None
    assert str(d.signals["Command"]) == "AccelCutoff" and str(d.signals["AccelCutoff"]) == "20.25Hz"
    assert d.signals["Response"] == 0 or str(d.signals["Response"]) == "Request"


@pytest.mark.parametrize("argv,needle", [
    (["0E5#010"], "odd number of hex digits"),
    (["0E5#zz"], "hex digits"),
    (["0E5#010203040506070809"], "DLC > 8"),
    (["0E5#R9"], "DLC 9 > 8"),
    (["800#00"], "above 0x7FF"),
    (["12#00"], "3 hex digits"),
    (["0E5#01..02"], "'.'"),
    (["0E5##101"], "CAN FD"),
    (["0E5#01", "Roll=1"], "raw frame"),
    (["IMU_Foo"], "unknown message 'IMU_Foo'"),
    (["IMU_Angles", "Rol=1"], "unknown signal 'Rol'"),
    (["IMU_Angles", "AngleCounter=256"], "out of range"),
    (["IMU_Angles", "Roll=4000"], "out of range"),
    (["IMU_Angles", "AngleFilter=nope"], "choices"),
    (["IMU_Angles", "Roll=nan"], "cannot encode IMU_Angles: cannot convert float NaN"),
    (["IMU_Angles", "Roll"], "SIGNAL=VALUE"),
    (["IMU_Config", "UnlockKey=1"], "multiplexer Command"),
    (["IMU_Config", "Command=Lock", "UnlockKey=1"], "belongs to Command=Unlock"),
    (["IMU_Config", "Command=Bitrate", "Bitrate=2000"], "out of range"),
    (["0E5#01", "--period", "0"], "--period"),
    (["0E5#01", "--count", "0"], "--count"),
])
def test_bad_input_exit_2_nothing_sent(argv: list[str], needle: str, capsys: pytest.CaptureFixture[str]) -> None:
    rc, got = _send(*argv)
    assert rc == 2
    assert got == []
    io = capsys.readouterr()
    err = io.err.strip()
    assert len(err.splitlines()) == 1, err
    assert err.startswith("vimu send: error:") and needle in err
    assert io.out == ""


def test_debug_shows_traceback_and_keeps_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["--debug", "send", "-i", "virtual", "-c", _channel(), "0E5#010203040506070809"]) == 2
    err = capsys.readouterr().err
    assert "Traceback (most recent call last)" in err and "DLC > 8" in err
    assert err.strip().splitlines()[-1].startswith("vimu send: error: malformed frame")


def test_no_bus_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["send", "-i", "no_such_interface", "0E5#01"]) == 2
    assert "error" in capsys.readouterr().err


@pytest.mark.crossprocess
def test_python_can_logger_sees_vimu_send(tmp_path: Path) -> None:
    """python-can's own ``can.logger`` (a separate process, udp_multicast with hop_limit=0) logs what we send."""
    group = f"239.74.163.{random.choice([x for x in range(10, 251)])}"
    log = tmp_path / "logger.blf"  # candump .log would drop the DLC of remote frames
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-u", "-m", "can.logger", "-i", "udp_multicast", "-c", group,
                             "--bus-kwargs", f"port={udp_port(group)}", "hop_limit=0", "-f", str(log)],
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    try:
        assert proc.stdout is not None
        banner = ""
        end = time.monotonic() + 10
        while "Connected to" not in banner and time.monotonic() < end:
            line = proc.stdout.readline()
            if not line:
                break
            banner += line
        assert "Connected to" in banner, banner
        time.sleep(0.2)
        tag = os.urandom(4)
        roll = random.randint(-900, 900) / 10
        sent = [f"6A5#{tag[:2].hex()}", f"1234567{random.randint(0, 9)}#{tag.hex()}", "5A3#R3"]
        for text in sent:
            assert cli.main(["send", "-i", "udp_multicast", "-c", group, text]) == 0
        rc = cli.main(["send", "-i", "udp_multicast", "-c", group, "IMU_Angles", f"Roll={roll}", "--base-id", "0x540"])
        assert rc == 0
        time.sleep(0.3)
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    with can.LogReader(str(log)) as reader:
        got = list(reader)
    # a Linux socket bound to python-can's port also gets other groups' traffic (IP_MULTICAST_ALL): keep ours
    ours_ids = {(0x6A5, False), (int(sent[1][:8], 16), True), (0x5A3, False), (0x542, False)}
    got = [m for m in got if (m.arbitration_id, m.is_extended_id) in ours_ids]
    assert [(m.arbitration_id, m.is_extended_id, m.is_remote_frame) for m in got] == [
        (0x6A5, False, False), (int(sent[1][:8], 16), True, False), (0x5A3, False, True), (0x542, False, False)]
    assert bytes(got[0].data) == tag[:2] and bytes(got[1].data) == tag
    assert got[2].dlc == 3
    d = Frames(0x540).decode(got[3])
    assert d is not None and d.signals["Roll"] == pytest.approx(roll)
