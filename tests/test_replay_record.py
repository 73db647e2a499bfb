"""vimu replay / record / decode (issue 7, section 3): configuration frames are not replayed unless asked, a replay
warns about IDs another node sends live, rotated recordings are listed oldest first, and a truncated or not
finalised log file is reported (exit 1 for decode and plot, exit 2 and nothing sent for replay)."""
from __future__ import annotations

import gzip
import re
import threading
import time
from pathlib import Path
from collections.abc import Iterator
from typing import Any

import can
import pytest

from vimu.firmware_sim.clock import RealClock
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.protocol import COMMANDS, UNLOCK_KEY, filler_values
from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise
from vimu.firmware_sim.store import NvStore
from vimu.tools import cli
from vimu.tools.record import rotated_files
from nodeutil import running, virtual_channel, wait_for_listeners

FRAMES = Frames()
T0 = 1_700_000_000.0


def _write(path: Path, messages: list[can.Message]) -> None:
    w = can.Logger(str(path))
    for m in messages:
        w.on_message_received(m)
    w.stop()


def _truncated_blf(full: Path, messages: list[can.Message], cut: Path) -> Path:
    """``messages`` written to ``full`` (a BLF), and its first 60 % of bytes to ``cut``."""
    _write(full, messages)
    raw = full.read_bytes()
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    return cut


def _gyro_frames() -> list[can.Message]:
    """:data:`N` IMU_Gyro frames 10 ms apart from :data:`T0`, GyroX counting up by 0.1 deg/s."""
    msgs = [FRAMES.encode("IMU_Gyro", {"GyroX": 0.1 * i, "GyroY": 0, "GyroZ": 0, "Temperature": 25.0})
            for i in range(N)]
    for i, m in enumerate(msgs):
        m.timestamp = T0 + i * 0.01
    return msgs


def _config_frame(command: str, t: float, **signals: Any) -> can.Message:
    code = COMMANDS[command]
    payload = {"Command": code, "Response": 0, "Write": 0, "ErrorCode": 0, **filler_values(code), **signals}
    data = FRAMES.message("IMU_Config").encode(payload, scaling=False, strict=False)
    return can.Message(timestamp=t, arbitration_id=CONFIG_ID, is_extended_id=False, data=bytes(data))


def _drain(bus: can.BusABC, quiet: float = 0.2, limit: int = 100_000) -> list[can.Message]:
    got = []
    while len(got) < limit and (m := bus.recv(timeout=quiet)) is not None:
        got.append(m)
    return got


# --- 1. replay: configuration frames, live IDs ---------------------------------------------------------------------
def _recording_with_config(path: Path) -> None:
    """0x100 frames, an Unlock and an AccelRange write of 16 g on 0x0E5, 0x101 frames, one extended 0x000000E5."""
    msgs = [can.Message(timestamp=T0 + i * 0.005, arbitration_id=0x100, is_extended_id=False, data=bytes([i]))
            for i in range(10)]
    msgs.append(_config_frame("Unlock", T0 + 0.06, UnlockKey=UNLOCK_KEY))
    msgs.append(_config_frame("AccelRange", T0 + 0.07, Write=1, AccelRange=16))
    msgs += [can.Message(timestamp=T0 + 0.08 + i * 0.005, arbitration_id=0x101, is_extended_id=False,
                         data=bytes([i])) for i in range(10)]
    msgs.append(can.Message(timestamp=T0 + 0.14, arbitration_id=0x0E5, is_extended_id=True, data=b"\x01"))
    _write(path, msgs)


def test_replay_leaves_config_frames_out_unless_asked(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "cfg.asc"
    _recording_with_config(path)
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as rx:
        assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path)]) == 0
        got = _drain(rx)
    err = capsys.readouterr().err
    assert not [m for m in got if m.arbitration_id == CONFIG_ID and not m.is_extended_id]
    assert [m.arbitration_id for m in got] == [0x100] * 10 + [0x101] * 10 + [0x0E5]  # extended 0x0E5: no config
    notes = [line for line in err.splitlines() if "0x0E5" in line]
    assert len(notes) == 1 and "2 frames" in notes[0] and "--include-config" in notes[0]

    with can.Bus(interface="virtual", channel=ch) as rx:
        assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path), "--include-config"]) == 0
        got = _drain(rx)
    err = capsys.readouterr().err
    config = [m for m in got if m.arbitration_id == CONFIG_ID and not m.is_extended_id]
    assert [bytes(m.data)[0] for m in config] == [COMMANDS["Unlock"], COMMANDS["AccelRange"]]
    assert len(got) == 23
    assert "left out" not in err


@pytest.fixture
def live_node(tmp_path: Path) -> Iterator[tuple[str, Node]]:
    """A node on a virtual bus, in real time in a thread (stopped at the end of the test, 30 s at most)."""
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as port:
        node = Node(RealClock(spin_ns=0), port=port, store=NvStore(tmp_path / "ee.json"), noise=Bmi160Noise.none())
        with running(node):
            yield ch, node


def test_replay_into_a_live_node_does_not_reconfigure_it(tmp_path: Path, live_node: tuple[str, Node],
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    ch, node = live_node
    path = tmp_path / "cfg.blf"
    _recording_with_config(path)
    assert node.config.raw["AccelRange"] == 8
    assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path)]) == 0
    time.sleep(0.1)  # the node services its receive FIFO every 10 ms
    assert node.config.raw["AccelRange"] == 8
    err = capsys.readouterr().err
    warning = [line for line in err.splitlines() if "warning" in line]
    assert len(warning) == 1 and "0x100" in warning[0] and "0x101" in warning[0]
    # the frames are effective when asked for: the node applies them
    assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path), "--include-config"]) == 0
    end = time.monotonic() + 2.0
    while node.config.raw["AccelRange"] == 8 and time.monotonic() < end:
        time.sleep(0.01)
    assert node.config.raw["AccelRange"] == 16


def _live_sender(ch: str, stop: threading.Event, arb: int = 0x100, period: float = 0.01, max_count: int = 1000
                 ) -> threading.Thread:
    def run() -> None:
        with can.Bus(interface="virtual", channel=ch) as tx:
            for i in range(max_count):
                if stop.is_set():
                    break
                tx.send(can.Message(arbitration_id=arb, is_extended_id=False, data=bytes([i % 256])))
                time.sleep(period)

    return threading.Thread(target=run, daemon=True)


def _ids_log(path: Path) -> None:
    _write(path, [can.Message(timestamp=T0 + i * 0.002, arbitration_id=(0x100, 0x102, 0x1ABCDE0)[i % 3],
                              is_extended_id=i % 3 == 2, data=bytes([i])) for i in range(30)])


def test_replay_warns_about_ids_sent_live(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "ids.log"
    _ids_log(path)
    ch = virtual_channel()
    stop = threading.Event()
    sender = _live_sender(ch, stop)
    with can.Bus(interface="virtual", channel=ch) as rx:
        sender.start()
        try:
            assert rx.recv(timeout=2.0) is not None  # the live sender is up
            assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path)]) == 0
        finally:
            stop.set()
            sender.join(timeout=5)
        got = [m for m in _drain(rx) if m.arbitration_id != 0x100]
    assert len(got) == 20  # the file's 0x102 and 0x1ABCDE0 frames were replayed
    err = capsys.readouterr().err
    warning = [line for line in err.splitlines() if "warning" in line]
    assert len(warning) == 1, err
    assert "0x100" in warning[0] and "0x102" not in warning[0] and "1ABCDE0" not in warning[0]
    assert "  " not in warning[0]


def test_replay_without_live_sender_does_not_warn(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "ids.log"
    _ids_log(path)
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as rx:
        assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path)]) == 0
        assert len(_drain(rx)) == 30
    assert "warning" not in capsys.readouterr().err


# --- 2. record --max-bytes: the order of the files ---------------------------------------------------------------
def test_rotated_files_are_listed_oldest_first(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    ch = virtual_channel()
    out = tmp_path / "rot.log"
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(cli.main(["record", "-i", "virtual", "-c", ch, "-o", str(out),
                                                               "--duration", "1.0", "--max-bytes", "2000"])))
    n = 200
    with can.Bus(interface="virtual", channel=ch, receive_own_messages=False) as tx:
        t.start()
        wait_for_listeners(ch, 2)
        for i in range(n):
            tx.send(can.Message(arbitration_id=0x100 + (i % 5), is_extended_id=False, data=i.to_bytes(2, "big")))
            time.sleep(0.002)
        t.join(timeout=5)
    assert rc == [0]
    files = rotated_files(out)
    assert len(files) >= 3
    assert files[-1] == out  # the given name holds the current, last segment
    assert all(re.fullmatch(r"rot_\d{4}-\d\d-\d\dT\d{6}_#\d{3}\.log", f.name) for f in files[:-1])
    contents = []
    for f in files:
        with can.LogReader(str(f)) as reader:
            contents.append(list(reader))
    assert all(contents)
    for before, after in zip(contents, contents[1:]):
        assert after[0].timestamp >= before[-1].timestamp
    counters = [int.from_bytes(bytes(m.data), "big") for c in contents for m in c]
    assert counters == list(range(n))
    assert int.from_bytes(bytes(contents[-1][-1].data), "big") == n - 1
    summary = capsys.readouterr().err.strip().splitlines()[-1]
    listed = summary.rsplit(": ", 1)[1].split(", ")
    assert [Path(x.strip()).name for x in listed] == [f.name for f in files]


def test_rotation_of_a_format_python_can_cannot_rotate_is_bad_input(tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["record", "-i", "virtual", "-c", virtual_channel(), "-o", str(tmp_path / "x.trc"),
                     "--duration", "0.2", "--max-bytes", "1000"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "--max-bytes" in err and ".trc" in err
    assert not (tmp_path / "x.trc").exists()


# --- 3. truncated and not finalised log files -----------------------------------------------------------------------
N = 300


def _counter_frames(n: int = N) -> list[can.Message]:
    return [can.Message(timestamp=T0 + i * 0.01, arbitration_id=0x333, is_extended_id=False,
                        data=i.to_bytes(2, "big") + b"\x00\x11\x22\x33\x44\x55") for i in range(n)]


def _decode(path: Path, capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, list[str], str]:
    rc = cli.main(["decode", str(path), *extra])
    io = capsys.readouterr()
    return rc, io.out.splitlines(), io.err


def _assert_strict_prefix(path: Path, full: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, whole, _ = _decode(full, capsys)
    assert rc == 0 and len(whole) == N
    rc, part, err = _decode(path, capsys)
    assert rc == 1
    assert 0 < len(part) < N
    assert part == whole[: len(part)]
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert path.name in lines[0] and f"{len(part)} frames read" in lines[0] and "warning" in lines[0]
    assert "  " not in lines[0]


def test_truncated_blf_decodes_a_prefix_with_a_warning_and_exit_1(tmp_path: Path,
                                                                  capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.blf"
    _write(full, _counter_frames())
    cut = tmp_path / "cut.blf"
    raw = full.read_bytes()
    cut.write_bytes(raw[: int(len(raw) * 0.6)])
    _assert_strict_prefix(cut, full, capsys)
    rc, _, err = _decode(cut, capsys)
    assert "truncated" in err and f"{int(len(raw) * 0.6)} of the {len(raw)} bytes" in err


def test_blf_of_a_killed_recorder_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """BLFWriter writes the sizes into the header only on stop(): a recorder killed before has a header saying 0."""
    full = tmp_path / "full.blf"
    _write(full, _counter_frames())
    killed = tmp_path / "killed.blf"
    w = can.BLFWriter(str(tmp_path / "live.blf"), max_container_size=1024)
    try:
        for m in _counter_frames():
            w.on_message_received(m)
        w.file.flush()
        killed.write_bytes((tmp_path / "live.blf").read_bytes())
    finally:
        w.stop()
    _assert_strict_prefix(killed, full, capsys)
    rc, _, err = _decode(killed, capsys)
    assert "not finalised" in err


def _cut_mid_line(raw: bytes, frac: float = 0.6) -> bytes:
    cut = int(len(raw) * frac)
    while raw[cut - 1:cut] in (b"\n", b" ") or raw[cut:cut + 1] in (b"\n", b" "):
        cut += 1
    return raw[:cut]


@pytest.mark.parametrize("suffix", [".asc", ".trc", ".log", ".csv"])
def test_text_log_cut_in_a_line_decodes_a_prefix_with_a_warning(tmp_path: Path, suffix: str,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / f"full{suffix}"
    _write(full, _counter_frames())
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(_cut_mid_line(full.read_bytes()))
    _assert_strict_prefix(cut, full, capsys)


def test_candump_log_cut_in_the_data_is_not_a_short_frame(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.log"
    _write(full, _counter_frames())
    raw = full.read_bytes()
    cut = raw.index(b"#", len(raw) // 2) + 5  # "333#0096" of "333#0096001122334455"
    path = tmp_path / "cut.log"
    path.write_bytes(raw[:cut])
    _assert_strict_prefix(path, full, capsys)


def test_asc_without_end_triggerblock_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.asc"
    _write(full, _counter_frames())
    text = full.read_text()
    assert text.rstrip().endswith("End TriggerBlock")
    lines = text.splitlines(keepends=True)
    path = tmp_path / "cut.asc"
    path.write_text("".join(lines[: len(lines) // 2]))
    _assert_strict_prefix(path, full, capsys)


def test_truncated_gzip_log_is_reported(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    full = tmp_path / "full.log"
    _write(full, _counter_frames())
    raw = gzip.compress(full.read_bytes())
    path = tmp_path / "cut.log.gz"
    path.write_bytes(raw[: int(len(raw) * 0.6)])
    _assert_strict_prefix(path, full, capsys)


def test_decode_csv_of_a_truncated_blf_writes_what_it_read(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = _truncated_blf(tmp_path / "g.blf", _gyro_frames(), tmp_path / "gcut.blf")
    out = tmp_path / "sig.csv"
    rc, _, err = _decode(cut, capsys, "--csv", str(out))
    assert rc == 1
    rows = out.read_text().splitlines()[1:]
    m = re.search(r"(\d+) frames read", err)
    assert m is not None and 0 < int(m.group(1)) < N and len(rows) == int(m.group(1))


def test_replay_refuses_a_truncated_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cut = _truncated_blf(tmp_path / "full.blf", _counter_frames(), tmp_path / "cut.blf")
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as rx:
        assert cli.main(["replay", "-i", "virtual", "-c", ch, str(cut)]) == 2
        assert rx.recv(timeout=0.2) is None
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "truncated" in err and "frames read" in err and "nothing sent" in err


def test_plot_of_a_truncated_file_plots_what_it_read_and_exits_1(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    cut = _truncated_blf(tmp_path / "g.blf", _gyro_frames(), tmp_path / "gcut.blf")
    png = tmp_path / "fig.png"
    assert cli.main(["plot", str(cut), "--signals", "GyroX", "-o", str(png)]) == 1
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    warning = [line for line in capsys.readouterr().err.splitlines() if "warning" in line]
    assert len(warning) == 1 and "gcut.blf" in warning[0] and "frames read" in warning[0]
