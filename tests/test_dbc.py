"""dbc/vimu.dbc: the one definition of every frame."""
from __future__ import annotations

import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import cantools
import pytest

from vimu import dbc
from vimu.firmware_sim import params
from vimu.firmware_sim.frames import CONFIG_ID, OUTPUT_NAMES, Frames
from vimu.firmware_sim.protocol import COMMANDS, ERROR_CODES


def test_loads_strict_without_warnings() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        db = cantools.database.load_file(str(dbc.PATH), strict=True)
    assert {m.name for m in db.messages} >= set(OUTPUT_NAMES) | {"IMU_Config"}
    dump = subprocess.run([sys.executable, "-m", "cantools", "dump", str(dbc.PATH)], capture_output=True, text=True)
    assert dump.returncode == 0
    assert dump.stderr == ""
    assert "IMU_Config" in dump.stdout


def test_datasheet_layout_and_units() -> None:
    db = dbc.load()
    accel = db.get_message_by_frame_id(0x100)
    assert [s.name for s in accel.signals] == ["AccelX", "AccelY", "AccelZ"]
    for s in accel.signals:
        assert (s.length, s.is_signed, s.scale, s.unit, s.byte_order) == (16, True, 0.001, "g", "little_endian")
    assert accel.signals[2].start == 32  # bytes 6-7 unused
    gyro = db.get_message_by_frame_id(0x101)
    assert [s.name for s in gyro.signals] == ["GyroX", "GyroY", "GyroZ", "Temperature"]
    assert [s.scale for s in gyro.signals] == [0.1, 0.1, 0.1, 0.1]
    assert gyro.get_signal_by_name("Temperature").unit == "degC"
    angles = db.get_message_by_name("IMU_Angles")
    for name in ("Roll", "Pitch", "Yaw"):
        s = angles.get_signal_by_name(name)
        assert (s.length, s.is_signed, s.scale, s.unit) == (16, True, 0.1, "deg")
    cycle = {m.name: m.cycle_time for m in db.messages}
    assert cycle["IMU_Accel"] == cycle["IMU_Gyro"] == cycle["IMU_Angles"] == 10
    assert cycle["IMU_Status"] == cycle["IMU_StatusTasks"] == 100


@pytest.mark.parametrize("name", [m.name for m in dbc.load().messages if not m.is_multiplexed()])
def test_every_plain_frame_round_trips(name: str) -> None:
    f = Frames()
    msg = f.message(name)
    values = {}
    for i, s in enumerate(msg.signals):
        lo, hi = float(s.minimum), float(s.maximum)
        values[s.name] = lo + (hi - lo) * (i + 1) / (len(msg.signals) + 2)
    data = f.encode_data(name, values)
    decoded = msg.decode(data, decode_choices=False)
    for s in msg.signals:  # integers to their resolution, float32 signals to float32's
        tol = {"rel": 1e-6} if s.is_float else {"abs": s.scale}
        assert decoded[s.name] == pytest.approx(values[s.name], **tol)


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_config_command_round_trips(command: str) -> None:
    msg = dbc.load().get_message_by_name("IMU_Config")
    code = COMMANDS[command]
    values = {"Command": code, "Response": 1, "Write": 1, "ErrorCode": 3}
    for s in msg.signals:
        if s.multiplexer_ids and code in s.multiplexer_ids:
            values[s.name] = s.maximum if not s.is_float else 1.25e-7
    data = msg.encode(values, scaling=True)
    assert msg.decode(data, decode_choices=False) == pytest.approx(values)


def test_every_parameter_and_error_code_is_named() -> None:
    msg = dbc.load().get_message_by_name("IMU_Config")
    cmd = msg.get_signal_by_name("Command")
    for p in params.PARAMS:
        assert cmd.choices[p.command] == p.signal
    assert set(ERROR_CODES) >= {"Ack", "UnknownCommand", "WrongDlc", "OutOfRange", "Locked", "BadKey"}
    assert ERROR_CODES["Ack"] == 0


def test_output_ids_move_with_base_and_config_id_never() -> None:
    f = Frames(0x300)
    assert f.output_ids() == list(range(0x300, 0x30A))
    assert f.frame_id("IMU_Config") == CONFIG_ID
    m = f.encode("IMU_Angles", {"Roll": 12.3, "Pitch": -4.5, "Yaw": 170.0, "AngleFilter": 0, "AngleValid": 1,
                                "AngleFallback": 0, "AngleSpeedAided": 0, "AngleInputLate": 0, "AngleCounter": 7})
    assert m.arbitration_id == 0x302
    d = f.decode(m)
    assert d is not None and d.name == "IMU_Angles" and d.signals["Roll"] == pytest.approx(12.3)
    assert Frames(0x100).decode(m) is None or Frames(0x100).decode(m).name != "IMU_Angles"


def test_values_saturate_at_the_int16_range() -> None:
    f = Frames()
    d = f.message("IMU_Accel").decode(f.encode_data("IMU_Accel", {"AccelX": 99.0, "AccelY": -99.0, "AccelZ": 0}))
    assert d["AccelX"] == pytest.approx(32.767) and d["AccelY"] == pytest.approx(-32.768)


# --- the parse kept in the user's cache (a command line starts faster) ------------------------------------------
def _parse_forbidden(monkeypatch: pytest.MonkeyPatch) -> None:
    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError("parsed although the cache holds this DBC")

    monkeypatch.setattr(cantools.database, "load_file", refuse)


def test_a_cached_parse_is_the_parse_and_no_parse_again(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    parsed = dbc.load_file(dbc.PATH, tmp_path)
    assert len(list(tmp_path.iterdir())) == 1
    _parse_forbidden(monkeypatch)
    cached = dbc.load_file(dbc.PATH, tmp_path)
    assert cached is not parsed and cached.as_dbc_string() == parsed.as_dbc_string()
    for msg in parsed.messages:  # the codecs too: every frame decodes the same (or fails the same way)
        for data in (bytes(msg.length), bytes(range(1, msg.length + 1))):
            assert _decoded(cached.get_message_by_name(msg.name), data) == _decoded(msg, data), msg.name


def test_a_cache_entry_of_another_make_is_parsed_around(tmp_path: Path) -> None:
    import hashlib
    import pickle

    expected = dbc.load_file(dbc.PATH).as_dbc_string()
    dbc.load_file(dbc.PATH, tmp_path)
    (entry,) = tmp_path.iterdir()
    pickled = pickle.dumps(dbc.load_file(dbc.PATH))
    moved = pickled.replace(b"cantools.database.can.database", b"cantools.database.can.databasx")
    renamed = pickled.replace(b"\x8c\x08Database", b"\x8c\x08Databasx")
    assert moved != pickled and renamed != pickled
    for foreign in (moved, renamed, pickle.dumps({"not": "a database"}), b"\x80\x09" + pickled[2:]):
        entry.write_bytes(hashlib.sha256(foreign).digest() + foreign)  # whole, but not this vimu's
        assert dbc.load_file(dbc.PATH, tmp_path).as_dbc_string() == expected
        assert pickle.loads(entry.read_bytes()[32:]).as_dbc_string() == expected  # written anew


def _decoded(msg: Any, data: bytes) -> object:
    try:
        return msg.decode(data, decode_choices=False)
    except Exception as exc:  # noqa: BLE001 - two parses compared: whatever one raises, the other must raise alike
        return repr(exc)


def test_a_changed_dbc_is_parsed_afresh(tmp_path: Path) -> None:
    copy = tmp_path / "vimu.dbc"
    copy.write_bytes(dbc.PATH.read_bytes())
    cache = tmp_path / "cache"
    assert dbc.load_file(copy, cache).get_message_by_name("IMU_Gyro").get_signal_by_name("Temperature").unit == "degC"
    copy.write_text(copy.read_text(encoding="cp1252").replace('"degC"', '"K"'), encoding="cp1252")
    assert dbc.load_file(copy, cache).get_message_by_name("IMU_Gyro").get_signal_by_name("Temperature").unit == "K"
    assert len(list(cache.iterdir())) == 2


def test_a_bad_or_unwritable_cache_is_parsed_around(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    expected = dbc.load_file(dbc.PATH).as_dbc_string()
    dbc.load_file(dbc.PATH, tmp_path)
    (entry,) = tmp_path.iterdir()
    entry.write_bytes(entry.read_bytes()[:1000])  # cut short
    assert dbc.load_file(dbc.PATH, tmp_path).as_dbc_string() == expected
    _parse_forbidden(monkeypatch)  # and written anew
    assert dbc.load_file(dbc.PATH, tmp_path).as_dbc_string() == expected
    monkeypatch.undo()
    blob = entry.read_bytes()
    for n in [*range(0, len(blob), len(blob) // 97), *range(len(blob) - 40, len(blob))]:  # cut short anywhere
        entry.write_bytes(blob[:n])
        assert dbc.load_file(dbc.PATH, tmp_path).as_dbc_string() == expected
    blocked = tmp_path / "file"
    blocked.write_text("")  # a cache directory that is a file: no cache, no error
    assert dbc.load_file(dbc.PATH, blocked / "dbc").as_dbc_string() == expected
