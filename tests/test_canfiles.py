"""vimu record / replay / decode / plot: files through python-can's writers and readers, on in-process virtual buses."""
from __future__ import annotations

import csv
import statistics
import threading
import time
from pathlib import Path

import can
import pytest

from vimu.firmware_sim.frames import Frames
from vimu.tools import cli
from vimu.tools.record import rotated_files
from nodeutil import virtual_channel, wait_for_listeners

FORMATS = (".trc", ".asc", ".blf", ".log", ".csv")
# timestamp resolution of each format (seconds) when read back
RESOLUTION = {".trc": 2e-6, ".asc": 2e-6, ".blf": 2e-6, ".log": 2e-6, ".csv": 2e-6}


def _sample_frames() -> list[can.Message]:
    frames = Frames()
    out = []
    for i in range(20):
        out.append(frames.encode("IMU_Angles", {"Roll": i * 0.5, "Pitch": -i * 0.1, "Yaw": 10.0, "AngleFilter": 0,
                                                "AngleValid": 1, "AngleFallback": 0, "AngleSpeedAided": 0,
                                                "AngleInputLate": 0,
                                                "AngleCounter": i}))
        out.append(can.Message(arbitration_id=0x333, is_extended_id=False, data=bytes([i, 2, 3])))
        out.append(can.Message(arbitration_id=0x1ABCDE0 + i, is_extended_id=True, data=b""))
    return out


def _record(tmp_path: Path, name: str, frames: list[can.Message], *extra: str) -> tuple[list[can.Message], Path, int]:
    """Run ``vimu record`` in a thread on a virtual bus, send ``frames``; the frames as the recorder's bus got them."""
    ch = virtual_channel()
    out = tmp_path / name
    rc: list[int] = []
    t = threading.Thread(target=lambda: rc.append(cli.main(["record", "-i", "virtual", "-c", ch, "-o", str(out),
                                                               "--duration", "1.0", *extra])))
    with can.Bus(interface="virtual", channel=ch, receive_own_messages=False) as tx, \
            can.Bus(interface="virtual", channel=ch) as spy:
        t.start()
        wait_for_listeners(ch, 3)
        for m in frames:
            tx.send(m)
            time.sleep(0.002)
        seen = [spy.recv(timeout=1.0) for _ in frames]
        t.join(timeout=5)
    assert rc == [0]
    return [m for m in seen if m is not None], out, rc[0]


@pytest.mark.slow
@pytest.mark.parametrize("suffix", FORMATS)
def test_record_reads_back(tmp_path: Path, suffix: str) -> None:
    sent = _sample_frames()
    seen, out, _ = _record(tmp_path, f"cap{suffix}", sent)
    assert len(seen) == len(sent)
    with can.LogReader(str(out)) as reader:
        back = list(reader)
    assert len(back) == len(sent)
    for a, b in zip(seen, back):
        assert b.arbitration_id == a.arbitration_id
        assert b.is_extended_id == a.is_extended_id
        assert bytes(b.data) == bytes(a.data)
        assert b.dlc == a.dlc
    # timestamps: the offsets from the first frame survive within the format's resolution
    for a, b in zip(seen, back):
        assert abs((b.timestamp - back[0].timestamp) - (a.timestamp - seen[0].timestamp)) <= RESOLUTION[suffix]


def test_trc_is_pcan_2_1_and_default(tmp_path: Path) -> None:
    _, out, _ = _record(tmp_path, "noext", _sample_frames()[:3])
    trc = tmp_path / "noext.trc"
    assert trc.exists() and not out.exists()
    first = trc.read_text().splitlines()[0]
    assert first == ";$FILEVERSION=2.1"
    with can.LogReader(str(trc)) as reader:
        assert [m.arbitration_id for m in reader] == [0x102, 0x333, 0x1ABCDE0]


def test_format_flag_adds_extension(tmp_path: Path) -> None:
    _record(tmp_path, "x", _sample_frames()[:3], "-f", "asc")
    assert (tmp_path / "x.asc").exists()


def test_record_bad_extension_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["record", "-i", "virtual", "-c", virtual_channel(), "-o", str(tmp_path / "x.foo")]) == 2
    err = capsys.readouterr().err
    assert "unknown log format '.foo'" in err and len(err.strip().splitlines()) == 1


def test_rotation_makes_several_files(tmp_path: Path) -> None:
    frames = [can.Message(arbitration_id=0x100 + (i % 5), is_extended_id=False, data=bytes(8)) for i in range(200)]
    _record(tmp_path, "rot.log", frames, "--max-bytes", "2000")
    files = rotated_files(tmp_path / "rot.log")
    assert len(files) >= 3
    total = 0
    for f in files:
        with can.LogReader(str(f)) as reader:
            total += len(list(reader))
    assert total == len(frames)


# --- replay ------------------------------------------------------------------------------------------------------
def _write_log(path: Path, n: int = 30, gap: float = 0.02) -> None:
    w = can.Logger(str(path))
    t0 = 1_700_000_000.0
    for i in range(n):
        w.on_message_received(can.Message(timestamp=t0 + i * gap, arbitration_id=0x100 + (i % 3),
                                          is_extended_id=False, data=bytes([i])))
    w.stop()


def _replay(path: Path, *extra: str) -> list[can.Message]:
    ch = virtual_channel()
    got: list[can.Message] = []
    with can.Bus(interface="virtual", channel=ch) as rx:
        assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path), *extra]) == 0
        while (m := rx.recv(timeout=0.2)) is not None:
            got.append(m)
    return got


@pytest.mark.parametrize("speed", [1.0, 2.0])
def test_replay_preserves_timing(tmp_path: Path, speed: float) -> None:
    path = tmp_path / "t.asc"
    _write_log(path, n=30, gap=0.02)
    got = _replay(path, "--speed", str(speed))
    assert [m.data[0] for m in got] == list(range(30))
    gaps = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert statistics.median(gaps) == pytest.approx(0.02 / speed, abs=0.003)
    assert got[-1].timestamp - got[0].timestamp == pytest.approx(29 * 0.02 / speed, abs=0.05)


def test_replay_filters_ids(tmp_path: Path) -> None:
    path = tmp_path / "f.log"
    _write_log(path, n=30, gap=0.001)
    got = _replay(path, "--id-filter", "100,0x102-102")
    assert {m.arbitration_id for m in got} == {0x100, 0x102}
    assert len(got) == 20


@pytest.mark.parametrize("content,name", [(b"\x00garbage\xff" * 30, "bad.blf"), (b"not a log\n", "bad.asc"),
                                          (b"", "empty.log")])
def test_replay_corrupt_file_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str], content: bytes,
                                    name: str) -> None:
    path = tmp_path / name
    path.write_bytes(content)
    ch = virtual_channel()
    with can.Bus(interface="virtual", channel=ch) as rx:
        assert cli.main(["replay", "-i", "virtual", "-c", ch, str(path)]) == 2
        assert rx.recv(timeout=0.1) is None
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "cannot read" in err


def test_replay_missing_file_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli.main(["replay", "-i", "virtual", "-c", virtual_channel(), str(tmp_path / "nope.trc")]) == 2
    assert "no such file" in capsys.readouterr().err


# --- decode / plot -------------------------------------------------------------------------------------------------
def _imu_log(path: Path, base: int = 0x100) -> None:
    frames = Frames(base)
    w = can.Logger(str(path))
    t0 = 1_700_000_000.0
    for i in range(10):
        a = frames.encode("IMU_Angles", {"Roll": i * 1.5, "Pitch": -2.0, "Yaw": 0, "AngleFilter": 1,
                                         "AngleValid": 1, "AngleFallback": 0, "AngleSpeedAided": 0,
                                         "AngleInputLate": 0, "AngleCounter": i})
        a.timestamp = t0 + i * 0.01
        w.on_message_received(a)
        g = frames.encode("IMU_Gyro", {"GyroX": 0.1 * i, "GyroY": 0, "GyroZ": 0, "Temperature": 25.0})
        g.timestamp = t0 + i * 0.01 + 0.002
        w.on_message_received(g)
    w.on_message_received(can.Message(timestamp=t0 + 0.2, arbitration_id=0x555, is_extended_id=False, data=b"\xAB"))
    w.stop()


def test_decode_text(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "d.blf"
    _imu_log(path)
    assert cli.main(["decode", str(path)]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert len(lines) == 21
    assert "IMU_Angles" in lines[2] and "Roll=1.5 deg" in lines[2] and "AngleFilter=ekf-gps" in lines[2]
    assert "Temperature=25 degC" in lines[1]
    assert "555" in lines[-1] and "AB" in lines[-1]


def test_decode_csv(tmp_path: Path) -> None:
    path = tmp_path / "d.trc"
    _imu_log(path, base=0x200)
    out = tmp_path / "sig.csv"
    assert cli.main(["decode", str(path), "--csv", str(out), "--base-id", "0x200"]) == 0
    with open(out, newline="") as fh:
        rows = list(csv.DictReader(fh))
        fh.seek(0)
        header = next(csv.reader(fh))
    assert header[0] == "t"
    assert header[1:] == ["IMU_Gyro.GyroX", "IMU_Gyro.GyroY", "IMU_Gyro.GyroZ", "IMU_Gyro.Temperature",
                          "IMU_Angles.Roll", "IMU_Angles.Pitch", "IMU_Angles.Yaw", "IMU_Angles.AngleFilter",
                          "IMU_Angles.AngleValid", "IMU_Angles.AngleFallback", "IMU_Angles.AngleSpeedAided",
                          "IMU_Angles.AngleInputLate",
                          "IMU_Angles.AngleCounter"]
    assert len(rows) == 20
    assert float(rows[2]["t"]) == pytest.approx(0.01, abs=1e-5)
    assert float(rows[2]["IMU_Angles.Roll"]) == pytest.approx(1.5)
    assert rows[2]["IMU_Gyro.GyroX"] == ""
    assert float(rows[3]["IMU_Gyro.Temperature"]) == pytest.approx(25.0)
    assert rows[3]["IMU_Angles.Roll"] == ""
    # at the default base the frames are unknown: nothing decoded
    out2 = tmp_path / "none.csv"
    assert cli.main(["decode", str(path), "--csv", str(out2)]) == 0
    assert out2.read_text().strip() == "t"


def test_plot_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    path = tmp_path / "p.log"
    _imu_log(path)
    png = tmp_path / "fig.png"
    assert cli.main(["plot", str(path), "--signals", "Roll,IMU_Angles.Pitch,GyroX", "-o", str(png)]) == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_unknown_signal_exit_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "p.log"
    _imu_log(path)
    assert cli.main(["plot", str(path), "--signals", "Rol", "-o", str(tmp_path / "f.png")]) == 2
    err = capsys.readouterr().err.strip()
    assert "unknown signal 'Rol'" in err and "Roll" in err and len(err.splitlines()) == 1
    assert not (tmp_path / "f.png").exists()


@pytest.mark.parametrize("suffix", [".blf", ".asc"])
def test_record_survives_a_channel_name_with_a_large_number(tmp_path: Path, suffix: str) -> None:
    """A virtual channel called e.g. "bench-2241308" has no channel number a log format can hold."""
    from vimu.tools.record import _file_channel

    msg = can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False, channel="bench-2241308")
    assert _file_channel(msg).channel is None
    assert _file_channel(can.Message(channel="vcan1")).channel == "vcan1"
    out = tmp_path / f"x{suffix}"
    with can.Logger(str(out)) as w:
        w.on_message_received(_file_channel(msg))
    got = list(can.LogReader(str(out)))
    assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x100, b"\x01")]


# --- files that are no CAN log: one line in words, the same in every tool ----------------------------------------
NOT_A_LOG = {
    "empty.blf": (b"", "an empty file (0 bytes), no CAN log"),
    "random.csv": (b"a,b,c,d\n1,2,3,4\nfoo,bar,baz,qux\n", "not a CAN log in python-can CSV format (its first "
                                                            "line is 'a,b,c,d'; python-can's CSV begins timestamp,"),
    "wide.csv": (b"t,ax,ay,az,gx,gy,gz,mx,my,mz\n0,0,0,-1,0,0,0,1,2,3\n", "not a CAN log in python-can CSV format"),
    "short.blf": (b"LOGG\x00", "not a CAN log in Vector BLF format (5 bytes, shorter than a BLF file header)"),
    "missing.trc": (None, "no such file"),
}


@pytest.mark.parametrize("tool", ["decode", "plot", "replay", "hil"])
@pytest.mark.parametrize("name", sorted(NOT_A_LOG))
def test_a_file_that_is_no_can_log_is_one_line_in_words_in_every_tool(tmp_path: Path, name: str, tool: str,
                                                                       capsys: pytest.CaptureFixture[str]) -> None:
    """Issue 20: a 0-byte .blf said "(unpack requires a buffer of 72 bytes)", a CSV that is no log "(ValueError: too
    many values to unpack)", ``hil --analyze missing.trc`` "[Errno 2] ..." where the rest say "no such file"."""
    content, expected = NOT_A_LOG[name]
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    argv = {"decode": ["decode", str(path)], "plot": ["plot", str(path), "--signals", "Roll", "-o",
                                                      str(tmp_path / "p.png")],
            "replay": ["replay", "-i", "virtual", "-c", virtual_channel(), str(path)],
            "hil": ["hil", "--analyze", str(path), "--no-plot"]}[tool]
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith(f"vimu {tool}: error: cannot read {str(path)!r}: {expected}"), err
    for python in ("unpack", "Error", "Errno", "buffer", "struct", "Traceback"):
        assert python not in err, err
    assert not list(tmp_path.glob("*.png")) and not list(tmp_path.glob("*.json"))


@pytest.mark.parametrize("suffix", [*FORMATS, ".db", ".log.gz"])
def test_a_damaged_log_is_read_or_refused_in_one_line_never_a_python_error(tmp_path: Path, suffix: str) -> None:
    """load_log catches what python-can's readers raise (canutils.READER_ERRORS), not Exception: a log cut short
    anywhere or with bytes flipped is read up to the damage or refused as BadInput, and nothing else escapes."""
    import random

    from vimu.tools.canutils import BadInput, load_log

    good = tmp_path / f"good{suffix}"
    with can.Logger(str(good)) as logger:
        for m in _sample_frames():
            logger(m)
    blob = good.read_bytes()
    assert len(load_log(good).messages) == 60
    rng = random.Random(suffix)
    damaged = [blob[:n] for n in sorted(rng.sample(range(1, len(blob)), 25))]
    for _ in range(25):
        flipped = bytearray(blob)
        for _ in range(rng.randint(1, 8)):
            flipped[rng.randrange(len(flipped))] = rng.randrange(256)
        damaged.append(bytes(flipped))
    for i, data in enumerate(damaged):
        path = tmp_path / f"bad{i}{suffix}"
        path.write_bytes(data)
        try:
            contents = load_log(path)
        except BadInput as exc:
            assert "\n" not in str(exc) and str(exc).startswith(f"cannot read {str(path)!r}: ")
        else:
            assert len(contents.messages) <= 60 + 1
