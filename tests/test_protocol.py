"""The 0x0E5 protocol: every command and every NACK path, on a node in virtual time."""
from __future__ import annotations

from pathlib import Path

import can
import pytest

from vimu.firmware_sim import params
from vimu.firmware_sim.frames import CONFIG_ID, Frames
from vimu.firmware_sim.protocol import COMMANDS, LOCK_TIMEOUT_S, UNLOCK_KEY
from vimu.firmware_sim.store import NvStore
from nodeutil import FRAMES, Harness, decode_config


@pytest.fixture
def h(tmp_path: Path) -> Harness:
    harness = Harness(store=NvStore(tmp_path / "ee.json"))
    harness.cycles(40)
    return harness


def test_read_every_parameter_gives_its_default(h: Harness) -> None:
    for p in params.PARAMS:
        r = h.request(p.signal)
        assert r["error"] == "Ack" and r["Response"] == 1 and r["Command"] == p.command
        assert r[p.signal] == p.default_raw, p.name


@pytest.mark.parametrize("name,text", [("accel-range", "4g"), ("gyro-range", "2000"), ("accel-cutoff", "40.50"),
                                       ("gyro-cutoff", "10.7"), ("rate", "50"), ("bitrate", "250k"),
                                       ("cf-alpha", "0.95"), ("can-id", "0x321"), ("mag-offset-x", "-60.5")])
def test_write_every_parameter(h: Harness, name: str, text: str) -> None:
    p = params.get(name)
    raw = p.parse(text)
    h.unlock()
    r = h.request(p.signal, write=True, **{p.signal: raw})
    assert r["error"] == "Ack" and r["Write"] == 1 and r[p.signal] == raw
    assert h.request(p.signal)[p.signal] == raw
    assert h.node.config.raw[p.signal] == raw


def test_write_while_locked_is_nacked_and_changes_nothing(h: Harness) -> None:
    crc = h.node.config_crc
    r = h.request("AccelRange", write=True, AccelRange=4)
    assert r["error"] == "Locked" and r["AccelRange"] == 8
    assert h.node.config_crc == crc and h.node.imu.accel_range == 8
    for action in ("Save", "Defaults", "Zero"):
        assert h.request(action)["error"] == "Locked"


def test_out_of_range_is_nacked_and_changes_nothing(h: Harness) -> None:
    h.unlock()
    crc = h.node.config_crc
    for signal, raw in [("AccelRange", 3), ("GyroRange", 300), ("AccelCutoff", 2000), ("OutputRate", 0),
                        ("CfAlpha", 10001), ("CanBaseId", 0x0E3), ("CanBaseId", 0x7EE)]:
        r = h.request(signal, write=True, **{signal: raw})
        assert r["error"] == "OutOfRange", (signal, raw)
        assert r[signal] == h.node.config.raw[signal]
    assert h.node.config_crc == crc


def test_filter_selection(h: Harness) -> None:
    h.unlock()
    for code in (1, 2, 3, 0):
        r = h.request("FilterType", write=True, FilterType=code)
        assert r["error"] == "Ack" and r["FilterType"] == code
        h.cycles(2)
        assert h.node.filter is not None and h.node.filter.code == code
    assert h.request("FilterType", write=True, FilterType=5)["error"] == "OutOfRange"


def test_unknown_command_and_wrong_dlc(h: Harness) -> None:
    r = decode_config(h.raw_request(bytes([0x99, 0, 0, 0, 0, 0, 0, 0])))
    assert r["Command"] == COMMANDS["Invalid"] and r["error"] == "UnknownCommand" and r["RejectedCommand"] == 0x99
    r = decode_config(h.raw_request(bytes([0x12, 0x02, 0, 0, 4])))
    assert r["Command"] == COMMANDS["AccelRange"] and r["error"] == "WrongDlc" and r["AccelRange"] == 8
    r = decode_config(h.raw_request(b""))
    assert r["Command"] == COMMANDS["Invalid"] and r["error"] == "WrongDlc"
    r = decode_config(h.raw_request(bytes([0xEE, 0])))
    assert r["error"] == "WrongDlc" and r["RejectedCommand"] == 0xEE
    r = decode_config(h.raw_request(bytes([0xFF] + [0] * 7)))
    assert r["error"] == "UnknownCommand"
    # a request that carries an error code is not a request
    payload = {"Command": 0x12, "Response": 0, "Write": 1, "ErrorCode": 3, "AccelRange": 4}
    r = decode_config(h.raw_request(bytes(FRAMES.encode("IMU_Config", payload, scaling=False).data)))
    assert r["error"] == "BadRequest" and r["AccelRange"] == 8 and h.node.config.raw["AccelRange"] == 8
    # a remote frame on 0x0E5
    r = decode_config(h.raw_request(b"", is_remote_frame=True))
    assert r["error"] == "WrongDlc"


def test_responses_and_other_ids_are_ignored(h: Harness) -> None:
    ack = FRAMES.encode("IMU_Config", {"Command": 0x12, "Response": 1, "Write": 0, "ErrorCode": 0, "AccelRange": 4},
                        scaling=False)
    assert h.raw_request(bytes(ack.data)) is None
    h.sent.clear()
    h.node.inject(can.Message(arbitration_id=0x0E6, data=bytes(8), is_extended_id=False))
    h.node.inject(can.Message(arbitration_id=CONFIG_ID, data=bytes(8), is_extended_id=True))
    h.cycles(1)
    assert not [m for m in h.sent if m.arbitration_id == CONFIG_ID]


def test_unlock_key_lock_and_timeout(h: Harness) -> None:
    assert h.request("Unlock", UnlockKey=UNLOCK_KEY ^ 1)["error"] == "BadKey"
    assert h.request("AccelRange", write=True, AccelRange=4)["error"] == "Locked"
    h.unlock()
    assert h.request("AccelRange", write=True, AccelRange=4)["error"] == "Ack"
    assert h.request("Lock")["error"] == "Ack"
    assert h.request("AccelRange", write=True, AccelRange=2)["error"] == "Locked"
    h.unlock()
    h.cycles(int(LOCK_TIMEOUT_S * 100) - 50)  # just inside the timeout
    assert h.request("AccelRange", write=True, AccelRange=2)["error"] == "Ack"  # refreshes the timer
    h.cycles(int(LOCK_TIMEOUT_S * 100) + 10)
    assert h.request("AccelRange", write=True, AccelRange=16)["error"] == "Locked"
    assert h.node.config.raw["AccelRange"] == 2


def test_identify(h: Harness) -> None:
    r = h.request("Identify")
    assert r["error"] == "Ack" and (r["FwMajor"], r["FwMinor"], r["FwPatch"]) == (0, 1, 0)
    assert r["ProtocolVersion"] == 1 and r["HwRevision"] == 1


def test_base_id_moves_all_outputs_at_once(h: Harness) -> None:
    h.unlock()
    assert h.request("CanBaseId", write=True, CanBaseId=0x200)["error"] == "Ack"
    h.sent.clear()
    h.cycles(20)
    ids = set(h.outputs())
    assert ids == set(range(0x200, 0x20A))
    # 0x0E5 still answers
    assert h.request("CanBaseId")["CanBaseId"] == 0x200


def test_save_reset_defaults(tmp_path: Path) -> None:
    store = NvStore(tmp_path / "ee.json")
    h = Harness(store=store)
    h.cycles(5)
    h.unlock()
    assert h.request("AccelRange", write=True, AccelRange=4)["error"] == "Ack"
    assert h.request("Bitrate", write=True, Bitrate=500)["error"] == "Ack"
    assert h.node.active_bitrate == 1000  # the bit rate waits for a reset
    assert h.request("Save")["error"] == "Ack"
    assert h.request("GyroRange", write=True, GyroRange=2000)["error"] == "Ack"  # not saved
    assert h.request("Reset")["error"] == "Ack"
    assert h.node.boots == 2
    assert h.node.active_bitrate == 500
    assert h.node.config.raw["AccelRange"] == 4 and h.node.imu.accel_range == 4
    assert h.node.config.raw["GyroRange"] == 250  # the unsaved change is gone
    assert h.request("AccelRange", write=True, AccelRange=8)["error"] == "Locked"  # reset locks
    h.unlock()
    assert h.request("Defaults")["error"] == "Ack"
    assert h.node.config.raw["AccelRange"] == 8
    assert store.load().config.raw["AccelRange"] == 4  # defaults are not saved until Save
    assert h.request("Save")["error"] == "Ack"
    assert store.load().config.raw["AccelRange"] == 8


def test_save_failure_is_nacked_and_flagged(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    h = Harness(store=NvStore(blocker / "ee.json"))
    h.cycles(5)
    h.unlock()
    assert h.request("Save")["error"] == "StoreFailed"
    h.sent.clear()
    h.cycles(12)
    status = [FRAMES.decode(m).signals for m in h.sent if m.arbitration_id == 0x103]
    assert status and status[-1]["ErrStoreWrite"] == 1


def test_zero_captures_offsets(tmp_path: Path) -> None:
    from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise

    h = Harness(store=NvStore(tmp_path / "ee.json"),
                noise=Bmi160Noise(accel_white_g=0.0, gyro_white_dps=0.0, accel_offset_g=0.02, gyro_offset_dps=0.5),
                seed=3)
    h.cycles(50)
    before = h.node.sample
    assert before is not None and max(abs(before.gyro_dps)) > 0.1
    h.unlock()
    assert h.request("Zero")["error"] == "Ack"
    h.cycles(2)
    s = h.node.sample
    assert s is not None
    assert max(abs(s.gyro_dps)) < 0.01
    assert s.accel_g == pytest.approx([0.0, 0.0, -1.0], abs=0.0005)


def test_zero_offsets_read_back_and_restore(tmp_path: Path) -> None:
    """What Zero captured can be read back (ZeroOffset), written (an import restores it), and is saved."""
    from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise

    h = Harness(store=NvStore(tmp_path / "ee.json"),
                noise=Bmi160Noise(accel_white_g=0.0, gyro_white_dps=0.0, accel_offset_g=0.02, gyro_offset_dps=0.5),
                seed=3)
    h.cycles(50)
    assert [h.request("ZeroOffset", ZoQuantity=1, ZoAxis=a)["ZoValue"] for a in range(3)] == [0.0, 0.0, 0.0]
    h.unlock()
    assert h.request("Zero")["error"] == "Ack"
    got = {(q, a): h.request("ZeroOffset", ZoQuantity=q, ZoAxis=a)["ZoValue"] for q in (0, 1) for a in range(3)}
    assert [got[(0, a)] for a in range(3)] == h.node.config.zero_accel  # float32 both ways: exact
    assert [got[(1, a)] for a in range(3)] == h.node.config.zero_gyro
    assert max(abs(got[(1, a)]) for a in range(3)) > 0.1  # a real capture, not zeros
    # written back (e.g. by vimu config import) after Defaults: the same readings as after the capture
    h.cycles(2)
    captured = h.node.sample
    assert h.request("Defaults")["error"] == "Ack" and h.node.config.zero_gyro == [0.0, 0.0, 0.0]
    for (q, a), v in got.items():
        r = h.request("ZeroOffset", write=True, ZoQuantity=q, ZoAxis=a, ZoValue=v)
        assert r["error"] == "Ack" and r["ZoValue"] == v
    h.cycles(2)
    assert captured is not None and h.node.sample is not None
    assert h.node.sample.gyro_dps == pytest.approx(captured.gyro_dps, abs=1e-9)
    assert h.request("Save")["error"] == "Ack"
    assert NvStore(tmp_path / "ee.json").load().config.zero_gyro == h.node.config.zero_gyro
    # out of range, wrong axis, locked: NACK, nothing changes
    assert h.request("ZeroOffset", write=True, ZoQuantity=0, ZoAxis=0, ZoValue=7.0)["error"] == "OutOfRange"
    assert h.request("ZeroOffset", write=True, ZoQuantity=0, ZoAxis=3, ZoValue=0.1)["error"] == "OutOfRange"
    assert h.request("ZeroOffset", write=True, ZoQuantity=1, ZoAxis=0, ZoValue=float("nan"))["error"] == "OutOfRange"
    h.request("Lock")
    assert h.request("ZeroOffset", write=True, ZoQuantity=1, ZoAxis=0, ZoValue=0.0)["error"] == "Locked"
    assert h.node.config.zero_gyro[0] == got[(1, 0)]


def test_magnetometer_frames_raw_and_compensated(h: Harness) -> None:
    """IMU_Mag (base+5) is the reading less the hard-iron offsets, IMU_MagRaw (base+6) the registers."""
    import numpy as np

    from vimu.firmware_sim.sensors.board import SensorBoard

    hh = Harness(board=SensorBoard.default(np.random.default_rng(0), hard_iron=np.array([-60.0, -40.0, -60.0]),
                                           mag_sigma=0.0))
    hh.unlock()
    for axis, value in zip("XYZ", (-60.0, -40.0, -60.0)):
        hh.request(f"MagOffset{axis}", write=True, **{f"MagOffset{axis}": round(value * 1000)})
    hh.sent.clear()
    hh.cycles(5)
    mag = [FRAMES.decode(m) for m in hh.sent if m.arbitration_id == 0x105]
    raw = [FRAMES.decode(m) for m in hh.sent if m.arbitration_id == 0x106]
    assert len(mag) == len(raw) == 5
    m, r = mag[-1].signals, raw[-1].signals
    field = np.array([m["MagX"], m["MagY"], m["MagZ"]])
    registers = np.array([r["MagRawX"], r["MagRawY"], r["MagRawZ"]])
    assert np.linalg.norm(field) == pytest.approx(47.0, abs=0.1)  # the Earth field at Bologna
    assert registers - field == pytest.approx([-60.0, -40.0, -60.0], abs=0.03)  # the hard iron, in the raw
    assert m["MagValid"] == 1 and m["MagDisturbed"] == 0 and m["MagSaturated"] == 0
    assert [d.signals["MagCounter"] for d in mag] == [d.signals["MagRawCounter"] for d in raw]
    hh.request("CanBaseId", write=True, CanBaseId=0x300)
    hh.sent.clear()
    hh.cycles(1)
    assert {m.arbitration_id for m in hh.sent} >= {0x305, 0x306}


def test_zero_input_pin(tmp_path: Path) -> None:
    from vimu.firmware_sim.sensors.bmi160 import Bmi160Noise

    h = Harness(noise=Bmi160Noise(0.0, 0.0, 0.0, 0.5), seed=1)
    h.cycles(40)
    pin = Frames().encode("SIM_Pins", {"ZeroInput": 1})
    h.node.inject(pin)
    h.cycles(2)
    assert h.node.sample is not None and max(abs(h.node.sample.gyro_dps)) < 0.01
    assert any(v != 0 for v in h.node.config.zero_gyro)


def test_tempcomp_coefficients(h: Harness) -> None:
    addr = {"TcQuantity": 1, "TcAxis": 2, "TcRange": 1, "TcCoef": 3}  # gyro z, 250 deg/s, D
    assert h.request("TempComp", **addr)["TcValue"] == 0.0
    assert h.request("TempComp", write=True, **addr, TcValue=0.5)["error"] == "Locked"
    h.unlock()
    r = h.request("TempComp", write=True, **addr, TcValue=0.5)
    assert r["error"] == "Ack" and r["TcValue"] == pytest.approx(0.5)
    h.cycles(3)
    # the compensation is subtracted (eq. 3.14): gyro z now reads -0.5 deg/s at rest
    assert h.node.sample is not None and h.node.sample.gyro_dps[2] == pytest.approx(-0.5, abs=0.01)
    bad = dict(addr, TcQuantity=0, TcRange=4)  # accel has only 4 ranges
    assert h.request("TempComp", write=True, **bad, TcValue=1.0)["error"] == "OutOfRange"
    assert h.request("TempComp", write=True, **dict(addr, TcAxis=3), TcValue=1.0)["error"] == "OutOfRange"
    assert h.request("TempComp", write=True, **addr, TcValue=float("nan"))["error"] == "OutOfRange"
    assert h.node.config.tc_get("gyro", 1, 2, 3) == 0.5


def test_status_frames_report_state(h: Harness) -> None:
    h.sent.clear()
    h.cycles(100)
    out = h.outputs()
    assert len(out[0x100]) == len(out[0x101]) == len(out[0x102]) == 100
    assert 9 <= len(out[0x103]) <= 11 and len(out[0x104]) == len(out[0x103])
    st = FRAMES.decode(out[0x103][-1]).signals
    assert st["CycleTimeLast"] == pytest.approx(10.0) and st["OverrunCount"] == 0
    assert st["ActiveFilter"] == "ekf-gps-mag" and st["ConfigUnlocked"] == 0  # the default filter
    tasks = FRAMES.decode(out[0x104][-1]).signals
    assert tasks["ConfigCrc"] == h.node.config.crc16()
    counters = [FRAMES.decode(m).signals["AngleCounter"] for m in out[0x102]]
    assert all((b - a) % 256 == 1 for a, b in zip(counters, counters[1:]))


def test_random_frames_never_crash_the_node_nor_change_a_locked_config(h: Harness) -> None:
    """Fuzz: 3000 random frames on 0x0E5 (any DLC, any bytes, remote or not). Every request gets exactly one
    answer that decodes through the DBC; the locked configuration never changes; the node keeps its cycle."""
    import numpy as np

    rng = np.random.default_rng(11)
    crc = h.node.config_crc
    answered = 0
    for _ in range(3000):
        dlc = int(rng.integers(0, 9))
        data = bytes(rng.integers(0, 256, dlc, dtype=np.uint8))
        if len(data) >= 8 and data[0] == 0x01:
            data = data[:4] + bytes(4)  # never the unlock key by chance
        remote = bool(rng.random() < 0.05)
        answer = h.raw_request(b"" if remote else data, is_remote_frame=remote)
        is_response = len(data) >= 2 and bool(data[1] & 0x01) and not remote
        if is_response:
            assert answer is None
            continue
        assert answer is not None
        FRAMES.message("IMU_Config").decode(bytes(answer.data))  # the DBC explains every answer
        answered += 1
    assert answered > 1000
    assert h.node.config_crc == crc
    assert len([m for m in h.sent if m.arbitration_id == 0x100]) == 1  # still one accel frame per cycle


def test_a_reply_the_dbc_cannot_encode_is_a_bad_request_not_a_stopped_node(h: Harness,
                                                                          caplog: pytest.LogCaptureFixture) -> None:
    """A stored value outside its signal's DBC range (a corrupt RAM copy): cantools' EncodeError on the reply is
    caught (as the protocol's real exceptions, not Exception) and answered Invalid/BadRequest; the node goes on."""
    h.node.config.raw["AccelRange"] = 300  # AccelRange is 8 bits in the DBC
    r = h.request("AccelRange")
    assert r["Command"] == COMMANDS["Invalid"] and r["error"] == "BadRequest" and r["RejectedCommand"] == 0x12
    assert any("EncodeError" in (rec.exc_text or "") for rec in caplog.records)
    h.node.config.raw["AccelRange"] = 8
    assert h.request("AccelRange")["AccelRange"] == 8
