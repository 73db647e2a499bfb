"""``vimu monitor``: the receive list's bookkeeping on synthetic frames, and the CLI against a node process."""
from __future__ import annotations

import io
import json
import os
import random
import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import can
import pytest

from vimu.firmware_sim.frames import Frames
from vimu.tools.monitor import ReceiveList, frame_bits, load_percent, receive_loop, render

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


@pytest.mark.slow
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
    return subprocess.run([sys.executable, "-m", "vimu", "monitor", *args], capture_output=True, text=True,
                          env=_env(), timeout=timeout, cwd=REPO)


@pytest.mark.slow
@pytest.mark.crossprocess
def test_cli_monitor_json_against_a_node(tmp_path: Path) -> None:
    group = f"239.74.163.{random.randint(10, 250)}"
    log = open(tmp_path / "node.log", "w")
    node = subprocess.Popen(
        [sys.executable, "-m", "vimu", "run", "-i", "udp_multicast", "-c", group, "--config-store",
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
    from vimu.tools import cli, monitor

    channel = f"test-monitor-{random.getrandbits(32):08x}"
    args = cli.build_parser().parse_args(["monitor", "-i", "virtual", "-c", channel, "--duration", "0.3"])
    out = io.StringIO()
    with can.Bus(interface="virtual", channel=channel) as tx:
        real_open = monitor.open_bus_of

        def open_and_send(a: types.SimpleNamespace, prog: str):  # type: ignore[no-untyped-def]
            opened = real_open(a, prog)
            tx.send(FRAMES.encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": -1.0}))
            return opened

        monkeypatch.setattr(monitor, "open_bus_of", open_and_send)
        assert monitor.main(args, out=out) == 0
    text = out.getvalue()
    assert "\x1b" not in text
    assert "IMU_Accel" in text and "AccelZ=-1 g" in text and "bus load" in text


# --- following the node's base ID (issue 20, 5) --------------------------------------------------------------
def _answer(command: str, write: bool = False, error: int = 0, response: int = 1, **signals: object) -> can.Message:
    """A node's answer on 0x0E5 (raw values; ``response=0``: a request, as ConfigClient builds it)."""
    from vimu.firmware_sim.protocol import COMMANDS, filler_values

    code = COMMANDS[command]
    payload = {"Command": code, "Response": response, "Write": int(write), "ErrorCode": error, **filler_values(code),
               **signals}
    return FRAMES.encode("IMU_Config", payload, scaling=False)


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def test_follower_asks_once_and_follows_every_can_id_answer() -> None:
    from vimu.tools.monitor import BaseFollower

    clock, sent = _Clock(), []
    rl = ReceiveList(Frames())
    f = BaseFollower(rl, sent.append, clock)
    f.poll()
    assert len(sent) == 1 and sent[0].arbitration_id == 0x0E5 and not sent[0].is_extended_id
    assert bytes(sent[0].data) == bytes(_answer("CanBaseId", response=0).data)  # the Get vimu config sends
    rl.add(FRAMES_AT_200.encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": -1.0}))
    clock.t = 0.02
    f.on_config(_answer("CanBaseId", CanBaseId=0x200))  # the node's answer to the Get
    assert f.base_id == 0x200 and rl.snapshot()[0].name == "IMU_Accel" and "0x200" in f.events[-1]
    # another terminal: vimu config set can-id 0x300 (a request, then its answer)
    f.on_config(_answer("CanBaseId", write=True, response=0, CanBaseId=0x300))  # a request says nothing yet
    assert f.base_id == 0x200
    f.on_config(_answer("CanBaseId", write=True, CanBaseId=0x300))
    assert f.base_id == 0x300 and "a can-id write answered" in f.source and "0x300" in f.events[-1]
    rl.add(Frames(0x300).encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": -1.0}))
    rows = {r.arbitration_id: r for r in rl.snapshot()}
    assert rows[0x300].name == "IMU_Accel" and rows[0x200].name == "IMU_Accel"  # silent since the move: as it was
    rl.add(FRAMES_AT_200.encode("IMU_Accel", {"AccelX": 0.0, "AccelY": 0.0, "AccelZ": -1.0}))
    assert {r.arbitration_id: r for r in rl.snapshot()}[0x200].name is None  # a frame after the move: not the node's
    for _ in range(400):  # placed rows and answers ask nothing more
        clock.t += 0.25
        f.poll()
    assert len(sent) == 1 and f.probes == 1


def test_follower_asks_again_for_rows_it_cannot_place_less_and_less_often() -> None:
    from vimu.tools.monitor import PROBE_GAP_MAX_S, BaseFollower

    clock, sent_at = _Clock(), []
    rl = ReceiveList(Frames())
    f = BaseFollower(rl, lambda m: sent_at.append(clock.t), clock)
    f.poll()
    clock.t = 1.1
    f.poll()
    assert "no answer" in f.source and "no node answered" in f.events[-1]
    arb = 0x500
    while clock.t < 300:  # foreign traffic: a new unknown ID every 0.5 s, never an answer
        clock.t += 0.25
        if int(clock.t * 4) % 2 == 0:
            rl.add(_msg(arb, b"\x00", clock.t))
            arb += 1
        f.poll()
    gaps = [b - a for a, b in zip(sent_at, sent_at[1:])]
    assert gaps == pytest.approx([2, 4, 8, 16, 32, 60, 60, 60], abs=0.6)
    assert max(gaps) <= PROBE_GAP_MAX_S + 0.5
    # an answer that moves the base: the node is decoded, the gap starts again at 2 s
    f.on_config(_answer("CanBaseId", CanBaseId=0x500))
    assert f.base_id == 0x500 and rl.snapshot()[0].name == "IMU_Accel"


def test_follower_asks_after_an_answered_reset_or_defaults_and_passive_sends_nothing() -> None:
    from vimu.tools.monitor import PROBE_SETTLE_S, BaseFollower

    clock, sent = _Clock(), []
    f = BaseFollower(ReceiveList(Frames()), sent.append, clock)
    f.poll()
    f.on_config(_answer("CanBaseId", CanBaseId=0x100))
    for command in ("Reset", "Defaults"):
        f.on_config(_answer(command, error=1))  # a NACK changed nothing
        clock.t += 1.0
        f.poll()
        n = len(sent)
        f.on_config(_answer(command))
        f.on_config(_answer("CanBaseId", CanBaseId=0x100))  # an answer from before the reboot does not cancel it
        clock.t += PROBE_SETTLE_S
        f.poll()
        assert len(sent) == n + 1, command
        f.on_config(_answer("CanBaseId", CanBaseId=0x100))
    passive_rl = ReceiveList(Frames())
    passive = BaseFollower(passive_rl, None, clock)
    for _ in range(10):
        passive_rl.add(_msg(0x600 + _, b"", clock.t))
        passive.on_config(_answer("Reset"))
        clock.t += 1.0
        passive.poll()
    assert passive.probes == 0 and "passive" in passive.source
    passive.on_config(_answer("CanBaseId", write=True, CanBaseId=0x600))
    assert passive.base_id == 0x600 and passive_rl.snapshot()[0].name == "IMU_Accel"


@pytest.fixture
def node_at_0x200(tmp_path: Path):  # type: ignore[no-untyped-def]
    """A node at base 0x200 on a virtual bus, in real time in a thread."""
    from vimu.firmware_sim.clock import RealClock
    from vimu.firmware_sim.node import Node
    from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
    from vimu.firmware_sim.store import NvStore
    from nodeutil import running

    ch = f"test-monitor-{random.getrandbits(32):08x}"
    with can.Bus(interface="virtual", channel=ch) as port:
        node = Node(RealClock(spin_ns=0), port=port, store=NvStore(tmp_path / "ee.json"), noise=Bmi160Noise.none())
        node.config.set_raw("can-id", 0x200)
        node.apply_config()
        with running(node):
            yield ch, node


def test_monitor_finds_the_node_and_follows_it_when_it_moves(node_at_0x200, capsys: pytest.CaptureFixture[str]
                                                            ) -> None:
    import threading

    from vimu.hil.client import ConfigClient
    from vimu.tools import cli, monitor

    ch, node = node_at_0x200

    def move() -> None:  # vimu config set can-id 0x300 from another terminal, 1 s into the monitor's run
        time.sleep(1.0)
        with can.Bus(interface="virtual", channel=ch) as bus:
            ConfigClient(bus).set("can-id", "0x300")

    mover = threading.Thread(target=move, daemon=True)
    args = cli.build_parser().parse_args(["monitor", "-i", "virtual", "-c", ch, "--duration", "2", "--json",
                                          "--id-filter", "200-3FF"])
    out = io.StringIO()
    mover.start()
    assert monitor.main(args, out=out) == 0
    mover.join(5)
    assert node.frames.base_id == 0x300
    rows = {r["id"]: r for r in json.loads(out.getvalue())}
    for base in (0x200, 0x300):
        assert [rows[base + k]["name"] for k in range(3)] == ["IMU_Accel", "IMU_Gyro", "IMU_Angles"], hex(base)
        assert rows[base + 2]["signals"]["Roll"] == pytest.approx(0.0, abs=1.0)
    assert 0x0E5 not in rows  # read to follow the node, not listed: the filter leaves it out
    err = capsys.readouterr().err
    assert "the node is at base 0x200 (CanBaseId answered on 0x0E5)" in err
    assert "the node is at base 0x300 (a can-id write answered on 0x0E5)" in err
    assert err.strip().splitlines()[-1].endswith("base 0x300 (the node's: a can-id write answered on 0x0E5)")


@pytest.mark.slow
@pytest.mark.parametrize("flags,requests", [((), 1), (("--passive",), 0), (("--base-id", "0x200"), 0)])
def test_monitor_sends_one_get_at_start_none_when_passive_or_given_the_base(flags: tuple[str, ...], requests: int,
                                                                             capsys: pytest.CaptureFixture[str]
                                                                             ) -> None:
    from vimu.tools import cli, monitor

    ch = f"test-monitor-{random.getrandbits(32):08x}"
    args = cli.build_parser().parse_args(["monitor", "-i", "virtual", "-c", ch, "--duration", "1.5", *flags])
    with can.Bus(interface="virtual", channel=ch) as listener:
        assert monitor.main(args, out=io.StringIO()) == 0
        heard = []
        while (m := listener.recv(0)) is not None:
            heard.append(m)
    assert len([m for m in heard if m.arbitration_id == 0x0E5]) == requests == len(heard)
    err = capsys.readouterr().err
    if requests:
        assert "no node answered Get can-id on 0x0E5 within 1 s: decoding at 0x100" in err
    assert ("base 0x200 (--base-id)" in err) == ("--base-id" in flags)


@pytest.mark.slow
@pytest.mark.crossprocess
def test_cli_monitor_follows_a_node_in_another_process_as_it_moves(tmp_path: Path) -> None:
    """The issue's case: a node at 0x200 (another process), the monitor without --base-id, and ``vimu config set
    can-id 0x300`` from a third process while the monitor runs."""
    from test_crossprocess import NodeProcess, _group

    group = _group()
    (tmp_path / "n").mkdir()
    node = NodeProcess(group, tmp_path / "n" / "ee.json", "--set", "can-id=0x200")
    try:
        mon = subprocess.Popen([sys.executable, "-m", "vimu", "monitor", "-i", "udp_multicast", "-c", group,
                                "--duration", "8", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, env=_env(), cwd=REPO)
        time.sleep(2.0)
        cfg = subprocess.run([sys.executable, "-m", "vimu", "config", "-i", "udp_multicast", "-c", group, "set",
                              "can-id", "0x300"], capture_output=True, text=True, env=_env(), cwd=REPO, timeout=60)
        out, err = mon.communicate(timeout=60)
    finally:
        node.stop(signal.SIGKILL)
    assert cfg.returncode == 0, cfg.stderr
    assert mon.returncode == 0, err
    rows = {row["id"]: row for row in json.loads(out)}
    for base in (0x200, 0x300):
        assert [rows.get(base + k, {}).get("name") for k in range(4)] == \
            ["IMU_Accel", "IMU_Gyro", "IMU_Angles", "IMU_Status"], (hex(base), sorted(rows))
    assert "the node is at base 0x200 (CanBaseId answered on 0x0E5)" in err
    assert "the node is at base 0x300 (a can-id write answered on 0x0E5)" in err
