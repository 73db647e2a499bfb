"""``vimu monitor``: the receive list's bookkeeping on synthetic frames, and the CLI against a node process."""
from __future__ import annotations

import io
import json
import os
import random
import signal
import subprocess
import sys
import types
from pathlib import Path

import can
import pytest

from firmware_sim.frames import Frames
from tools.monitor import ReceiveList, frame_bits, load_percent, receive_loop, render

REPO = Path(__file__).resolve().parents[1]
FRAMES = Frames()


def _msg(fid: int, data: bytes, ts: float, ext: bool = False, **kw: object) -> can.Message:
    return can.Message(arbitration_id=fid, data=data, timestamp=ts, is_extended_id=ext, **kw)


def test_cycle_times_and_counts() -> None:
    rl = ReceiveList(FRAMES)
    for ts in (0.0, 0.010, 0.018, 0.030, 0.041):
        rl.add(_msg(0x100, bytes(8), 100.0 + ts))
    rl.add(_msg(0x103, bytes(8), 100.0))
    rl.add(_msg(0x103, bytes(8), 100.1))
    rl.add(_msg(0x7FF, b"\x01", 100.0))
    rows = {r.arbitration_id: r for r in rl.snapshot()}
    assert [r.arbitration_id for r in rl.snapshot()] == [0x100, 0x103, 0x7FF]
    a = rows[0x100]
    assert a.name == "IMU_Accel" and a.count == 5 and a.dlc == 8
    assert a.cycle_ms_mean == pytest.approx(41 / 4)
    assert a.cycle_ms_last == pytest.approx(11.0)
    assert a.cycle_ms_min == pytest.approx(8.0)
    assert a.cycle_ms_max == pytest.approx(12.0)
    assert rows[0x103].cycle_ms_mean == pytest.approx(100.0) and rows[0x103].count == 2
    unknown = rows[0x7FF]
    assert unknown.name is None and unknown.count == 1 and unknown.cycle_ms_mean is None and unknown.signals is None
    assert rl.frames_total == 8


def test_standard_and_extended_same_number_are_two_rows() -> None:
    rl = ReceiveList(FRAMES)
    rl.add(_msg(0x100, bytes(8), 1.0))
    rl.add(_msg(0x100, bytes(8), 1.0, ext=True))
    rows = rl.snapshot()
    assert [(r.arbitration_id, r.extended) for r in rows] == [(0x100, False), (0x100, True)]
    assert rows[0].name == "IMU_Accel" and rows[1].name is None


def test_changed_bytes_tracking() -> None:
    rl = ReceiveList(FRAMES)
    rl.add(_msg(0x100, bytes([1, 2, 3, 4, 5, 6, 7, 8]), 0.0))
    assert rl.snapshot()[0].changed == []
    rl.add(_msg(0x100, bytes([1, 9, 3, 4, 5, 6, 7, 8]), 0.01))
    rl.add(_msg(0x100, bytes([1, 9, 3, 4, 5, 6, 7, 0]), 0.02))
    row = rl.snapshot()[0]
    assert row.changed == [1, 7] and row.changed_ever == [1, 7]
    assert row.data == bytes([1, 9, 3, 4, 5, 6, 7, 0])
    rl.add(_msg(0x100, bytes([0, 9, 3, 4, 5, 6, 7, 0]), 0.03))
    row = rl.snapshot()[0]
    assert row.changed == [0]  # cleared by the previous snapshot
    assert row.changed_ever == [0, 1, 7]
    rl.add(_msg(0x100, bytes([0, 9, 3, 4, 5, 6, 7, 0]), 0.04))
    assert rl.snapshot()[0].changed == []
    # highlighted on a terminal, plain otherwise
    rl.add(_msg(0x100, bytes([0, 9, 3, 4, 5, 6, 7, 1]), 0.05))
    text = "\n".join(render(rl.snapshot(), "hdr", highlight=True))
    assert "\x1b[7m01\x1b[0m" in text and "\x1b" not in "\n".join(render(rl.snapshot(), "hdr", highlight=False))


def test_frame_length_formula() -> None:
    # can-utils canbusload, worst-case stuffing
    assert frame_bits(8) == 47 + 64 + (34 + 64 - 1) // 4 == 135
    assert frame_bits(0) == 47 + 33 // 4 == 55
    assert frame_bits(8, extended=True) == 67 + 64 + (54 + 64 - 1) // 4 == 160
    assert frame_bits(2, extended=True) == 67 + 16 + (54 + 16 - 1) // 4 == 100


def test_bus_load_on_a_known_frame_mix() -> None:
    rl = ReceiveList(FRAMES)
    # one second: 300 standard 8-byte frames, 20 standard 0-byte remote frames, 50 extended 2-byte frames
    for i in range(300):
        rl.add(_msg(0x100 + i % 3, bytes(8), i / 300))
    for i in range(20):
        rl.add(can.Message(arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=8,
                           timestamp=i / 20))
    for i in range(50):
        rl.add(_msg(0x18FF0001, bytes(2), i / 50, ext=True))
    expected_bits = 300 * 135 + 20 * 55 + 50 * 100
    assert rl.bits == expected_bits
    assert load_percent(rl.bits, 1.0, 500_000) == pytest.approx(100 * expected_bits / 500_000)
    assert load_percent(rl.bits, 2.0, 1_000_000) == pytest.approx(100 * expected_bits / 2_000_000)
    assert load_percent(123, 0.0, 1_000_000) == 0.0
    rows = {r.arbitration_id: r for r in rl.snapshot()}
    assert rows[0x200].remote and rows[0x200].dlc == 8 and rows[0x200].bits == 20 * 55
    assert rl.interval_bits() == expected_bits and rl.interval_bits() == 0
    rl.add(_msg(0x100, bytes(8), 2.0))
    assert rl.interval_bits() == 135


def test_error_frames_counted_not_listed() -> None:
    rl = ReceiveList(FRAMES)
    rl.add(_msg(0x100, bytes(8), 0.0))
    for i in range(3):
        rl.add(can.Message(arbitration_id=0x20000004, is_error_frame=True, timestamp=0.001 * i, dlc=8,
                           data=bytes(8)))
    assert rl.error_frames == 3 and rl.frames_total == 1 and len(rl) == 1
    assert rl.last_error is not None and rl.last_error.is_error_frame
    assert rl.bits == 135


def test_lazy_decode_with_units_and_moved_base() -> None:
    rl = ReceiveList(Frames(0x200))
    rl.add(FRAMES_AT_200.encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.5, "AccelZ": -1.0}))
    rl.add(FRAMES_AT_200.encode("IMU_Angles", {"Roll": 1.5, "Pitch": 0.0, "Yaw": 0.0, "AngleFilter": 1,
                                               "AngleValid": 1, "AngleFallback": 0, "AngleSpeedAided": 0,
                                               "AngleInputLate": 0,
                                               "AngleCounter": 7}))
    rl.add(_msg(0x201, b"\x00", 0.0))  # IMU_Gyro at the moved base, too short: a decode error, not a crash
    rows = {r.arbitration_id: r for r in rl.snapshot()}
    acc = rows[0x200]
    assert acc.name == "IMU_Accel" and acc.signals == pytest.approx({"AccelX": 0.0, "AccelY": 0.5, "AccelZ": -1.0})
    assert acc.units == {"AccelX": "g", "AccelY": "g", "AccelZ": "g"}
    ang = rows[0x202]
    assert all(isinstance(v, (int, float)) for v in ang.signals.values())  # decode_choices=False by default
    assert rows[0x201].name == "IMU_Gyro" and rows[0x201].signals is None and rows[0x201].decode_error
    assert rl.snapshot(decode=False)[0].signals is None
    j = acc.as_json(1.0, 1_000_000)
    assert j["id"] == 0x200 and j["data"] == acc.data.hex() and j["cycle_ms"] is None
    json.dumps([r.as_json(1.0, 1_000_000) for r in rl.snapshot()])


FRAMES_AT_200 = Frames(0x200)


def test_receive_loop_on_a_virtual_bus() -> None:
    channel = f"test-monitor-{random.getrandbits(32):08x}"
    with can.Bus(interface="virtual", channel=channel) as rx, can.Bus(interface="virtual", channel=channel) as tx:
        for i in range(50):
            tx.send(_msg(0x100 + i % 2, bytes(8), float(i)))
        rl = ReceiveList(FRAMES)
        ticks: list[int] = []
        now = [0.0]

        def clock() -> float:
            now[0] += 0.01
            return now[0]

        receive_loop(rx, rl, 1.0, lambda: ticks.append(rl.frames_total), tick_s=0.25, clock=clock)
    assert rl.frames_total == 50 and len(rl) == 2
    assert ticks  # the refresh ran inside the loop


# --- the CLI -------------------------------------------------------------------------------------------------
def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(REPO)}


def _monitor(*args: str, timeout: float = 30) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "tools.cli", "monitor", *args], capture_output=True, text=True,
                          env=_env(), timeout=timeout, cwd=REPO)


@pytest.mark.crossprocess
def test_cli_monitor_json_against_a_node(tmp_path: Path) -> None:
    group = f"239.74.163.{random.randint(10, 250)}"
    log = open(tmp_path / "node.log", "w")
    node = subprocess.Popen(
        [sys.executable, "-m", "firmware_sim", "-i", "udp_multicast", "-c", group, "--config-store",
         str(tmp_path / "ee.json"), "--quiet"], cwd=REPO, env=_env(), stdout=subprocess.PIPE, stderr=log, text=True)
    try:
        from test_crossprocess import READY, wait_for_line

        wait_for_line(tmp_path / "node.log", READY, node)  # the banner and the check for another node: it runs
        r = _monitor("-i", "udp_multicast", "-c", group, "--duration", "2", "--json")
    finally:
        node.send_signal(signal.SIGKILL)
        node.wait(10)
        if node.stdout is not None:
            node.stdout.close()
        log.close()
    assert r.returncode == 0, r.stderr
    assert r.stderr.startswith(f"vimu monitor: bus udp_multicast channel {group} hop_limit=0")
    rows = {row["id"]: row for row in json.loads(r.stdout)}
    names = {0x100: "IMU_Accel", 0x101: "IMU_Gyro", 0x102: "IMU_Angles", 0x103: "IMU_Status",
             0x104: "IMU_StatusTasks"}
    for fid, name in names.items():
        assert fid in rows, sorted(rows)
        assert rows[fid]["name"] == name and rows[fid]["dlc"] == 8 and len(rows[fid]["data"]) == 16
    for fid in (0x100, 0x101, 0x102):
        assert rows[fid]["cycle_ms"] == pytest.approx(10.0, abs=1.0), hex(fid)
        assert rows[fid]["count"] > 100
        assert rows[fid]["cycle_ms_max"] >= rows[fid]["cycle_ms"]
    for fid in (0x103, 0x104):
        assert rows[fid]["cycle_ms"] == pytest.approx(100.0, abs=10.0), hex(fid)
    assert rows[0x100]["signals"]["AccelZ"] == pytest.approx(-1.0, abs=0.05)
    assert all(isinstance(v, (int, float)) for v in rows[0x102]["signals"].values())


def test_cli_missing_bus_is_one_line_exit_2() -> None:
    r = _monitor("-i", "socketcan", "-c", "vcan9", "--duration", "1")
    assert r.returncode == 2
    assert r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vimu monitor: error:"), r.stderr


def test_cli_in_process_not_a_tty_prints_the_list_once(monkeypatch: pytest.MonkeyPatch) -> None:
    from tools import cli, monitor

    channel = f"test-monitor-{random.getrandbits(32):08x}"
    args = cli.build_parser().parse_args(["monitor", "-i", "virtual", "-c", channel, "--duration", "0.3"])
    out = io.StringIO()
    with can.Bus(interface="virtual", channel=channel) as tx:
        real_open = monitor.open_bus_or_report

        def open_and_send(a: types.SimpleNamespace, prog: str):  # type: ignore[no-untyped-def]
            opened = real_open(a, prog)
            tx.send(FRAMES.encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": -1.0}))
            return opened

        monkeypatch.setattr(monitor, "open_bus_or_report", open_and_send)
        assert monitor.main(args, out=out) == 0
    text = out.getvalue()
    assert "\x1b" not in text
    assert "IMU_Accel" in text and "AccelZ=-1 g" in text and "bus load" in text
