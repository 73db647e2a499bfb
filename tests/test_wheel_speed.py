"""The ECU's wheel-speed frame: the model of the bike's sensors, the node listening on the bus (ID and wheel
configurable), the speed reaching ahrs' centripetal compensation, bad frames, and the ride with and without it."""
from __future__ import annotations

import math
from pathlib import Path

import can
import numpy as np
import pytest

from vimu.firmware_sim import scenarios
from vimu.firmware_sim.config import Config
from vimu.firmware_sim.filters.ahrs import Ahrs
from vimu.firmware_sim.filters.base import ImuSample
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.samples import Truth
from vimu.firmware_sim.scenarios.telemetry import Telemetry, write_telemetry
from vimu.firmware_sim.sensors.board import SensorBoard
from vimu.firmware_sim.sensors.wheel import WheelSpeed
from vimu.analysis.simulation import make_node, run
from vimu.firmware_sim.units import DEG, G0, RAD
from nodeutil import Harness

DT = 0.01
FRAMES = Frames()


def truth(t: float, v: float, phi: float = 0.0, f_x: float = 0.0) -> Truth:
    return Truth(t, np.array([phi, 0.0, 0.0]), np.zeros(3), np.array([f_x, 0.0, -G0]), np.array([v, 0.0, 0.0]))


def test_the_wheel_model_reads_high_leaned_slips_braking_and_comes_at_50_hz() -> None:
    w = WheelSpeed(np.random.default_rng(0), scale_sigma=0.0, noise_ms=0.0)
    front, rear = w.read(truth(0.0, 30.0))  # type: ignore[misc]
    assert front == pytest.approx(30.0, abs=0.003) and rear == pytest.approx(30.0, abs=0.003)
    assert w.read(truth(0.01, 30.0)) is None  # 100 Hz cycles, a 50 Hz frame
    leaned = w.read(truth(0.02, 30.0, phi=50 * DEG))
    assert leaned is not None
    expected = 30.0 * 0.30 / (0.30 - 0.06 * (1 - math.cos(50 * DEG)))  # the front tyre's smaller radius
    assert leaned[0] == pytest.approx(expected, abs=0.003) and leaned[0] > 31.5
    braking = w.read(truth(0.04, 30.0, f_x=-0.8 * G0))  # 0.8 g of braking: the front slips, the rear does not
    assert braking is not None
    assert braking[0] == pytest.approx(30.0 * (1 - 0.05 * 0.8), abs=0.003)
    assert braking[1] == pytest.approx(30.0, abs=0.003)
    assert w.read(truth(0.06, 0.3)) == (0.0, 0.0)  # too slow to time a tooth: the ECU reports 0


def steady_turn(tmp_path: Path, phi: float = 40 * DEG, v: float = 30.0, n: int = 2000) -> tuple[Telemetry, float]:
    """A recording of a steady balanced turn (no speed column): the accelerometer reads 1/cos(phi) g along z."""
    psi_dot = G0 * math.tan(phi) / v
    t = np.arange(n) * DT
    accel = np.tile([0.0, 0.0, -1.0 / math.cos(phi)], (n, 1))
    gyro = np.tile([0.0, psi_dot * math.sin(phi) * RAD, psi_dot * math.cos(phi) * RAD], (n, 1))
    path = tmp_path / "turn.csv"
    write_telemetry(path, t, accel, gyro)
    return Telemetry(path), v


def wheel_frame(front_kmh: float, rear_kmh: float, frame_id: int = 0x0F0, raw: bool = False) -> can.Message:
    data = FRAMES.message("ECU_WheelSpeed").encode({"WheelSpeedFront": front_kmh, "WheelSpeedRear": rear_kmh},
                                                   scaling=not raw)
    return can.Message(arbitration_id=frame_id, data=data, is_extended_id=False)


def ride_turn(tmp_path: Path, frame_id: int | None, wheel_id: int | None = None, phi: float = 40 * DEG,
              front_factor: float = 1.0) -> tuple[float, Harness]:
    """The node running ahrs on the steady turn, the ECU sending the wheel speed on ``frame_id`` at 50 Hz (the front
    wheel reads what a leaned tyre reads, times ``front_factor``); returns the median roll of the last 5 s."""
    source, v = steady_turn(tmp_path, phi)
    h = Harness(scenario=source)
    h.unlock()
    assert h.request("FilterType", write=True, FilterType=4)["ErrorCode"] == 0
    if wheel_id is not None:
        assert h.request("WheelSpeedId", write=True, WheelSpeedId=wheel_id)["ErrorCode"] == 0
    reads = v / (1 - 0.2 * (1 - math.cos(phi)))  # what the wheel reads leaned (the node's default crown 0.2)
    rolls = []
    for k in range(1800):
        if frame_id is not None and k % 2 == 0:
            h.node.inject(wheel_frame(reads * 3.6 * front_factor, 1.0, frame_id))
        h.cycles(1)
        rolls.append(h.node.attitude.roll)
    return float(np.median(rolls[-500:])), h


def test_the_node_takes_the_wheel_speed_from_the_bus_and_leans_in_a_balanced_turn(tmp_path: Path) -> None:
    with_frames, h = ride_turn(tmp_path, 0x0F0)
    without, _ = ride_turn(tmp_path, None)
    assert with_frames == pytest.approx(40.0, abs=0.5)  # the front wheel (default), corrected for the lean
    assert abs(without - 40.0) > 20.0
    assert h.node.wheel_frames == 900 and h.node.rx_errors == 0


def test_the_wheel_speed_id_is_a_parameter_and_the_old_id_is_ignored(tmp_path: Path) -> None:
    old_id, _ = ride_turn(tmp_path, 0x0F0, wheel_id=0x300)
    new_id, h = ride_turn(tmp_path, 0x300, wheel_id=0x300)
    assert abs(old_id - 40.0) > 20.0 and new_id == pytest.approx(40.0, abs=0.5)
    assert h.node.frames.wheel_id == 0x300 and h.node.config.raw["WheelSpeedId"] == 0x300


def test_the_wheel_source_picks_the_wheel_and_off_ignores_the_frame(tmp_path: Path) -> None:
    # the rear reads 1 km/h in ride_turn: taking it is no compensation to speak of
    front, _ = ride_turn(tmp_path, 0x0F0)
    cfg_roll = {}
    for source in ("rear", "off"):
        h = Harness(scenario=steady_turn(tmp_path)[0])
        h.unlock()
        assert h.request("FilterType", write=True, FilterType=4)["ErrorCode"] == 0
        code = {"off": 0, "front": 1, "rear": 2}[source]
        assert h.request("WheelSpeedSource", write=True, WheelSpeedSource=code)["ErrorCode"] == 0
        for k in range(1800):
            if k % 2 == 0:
                h.node.inject(wheel_frame(30.0 * 3.6, 1.0))
            h.cycles(1)
        cfg_roll[source] = h.node.attitude.roll
    assert front == pytest.approx(40.0, abs=0.5)
    assert abs(cfg_roll["rear"] - 40.0) > 20.0 and abs(cfg_roll["off"] - 40.0) > 20.0


def test_bad_wheel_frames_are_counted_and_no_reading_is_none(tmp_path: Path) -> None:
    h = Harness(scenario=steady_turn(tmp_path)[0])
    h.node.inject(can.Message(arbitration_id=0x0F0, data=b"\x10", is_extended_id=False))  # too short
    h.node.inject(can.Message(arbitration_id=0x0F0, is_remote_frame=True, dlc=4, is_extended_id=False))
    h.cycles(2)
    assert h.node.rx_errors == 1 and h.node.wheel_frames == 0
    # the CAN task empties the RX FIFO at the end of a cycle: the next cycle's filter has the reading
    h.node.inject(wheel_frame(3600, 1000, raw=True))  # 36.00 km/h: 10 m/s, the turn's lean corrected
    h.cycles(2)
    assert h.node.sample is not None and h.node.sample.speed_ms is not None
    h.cycles(1)  # one reading per frame: the cycle after has none (ahrs holds it)
    assert h.node.sample.speed_ms is None
    h.node.inject(wheel_frame(0xFFFF, 1000, raw=True))  # front: "invalid"
    h.cycles(2)
    assert h.node.wheel_frames == 2 and h.node.sample.speed_ms is None
    h.node.inject(wheel_frame(3600, 1000, raw=True))
    h.cycles(2)
    assert h.node.sample.speed_ms == pytest.approx(10.0 * (1 - 0.2 * (1 - math.cos(h.node.attitude.roll * DEG))),
                                                   rel=1e-3)
    # 8 bytes (an ECU that pads its frames) decode like 4
    h.node.inject(can.Message(arbitration_id=0x0F0, data=bytes(wheel_frame(36.0, 36.0).data) + bytes(4),
                              is_extended_id=False))
    h.cycles(2)
    assert h.node.wheel_frames == 4 and h.node.rx_errors == 1 and h.node.sample.speed_ms is not None


@pytest.mark.parametrize("name,value,error", [
    ("WheelSpeedId", 0x0E5, "OutOfRange"), ("WheelSpeedId", 0x102, "OutOfRange"), ("WheelSpeedId", 0x7F3, "OutOfRange"),
    ("CanBaseId", 0x0EC, "OutOfRange"),  # the output block 0x0EC..0x0F3 would cover the wheel-speed ID
    ("WheelSpeedId", 0x300, "Ack"), ("WheelSpeedSource", 3, "OutOfRange"), ("WheelCrownRatio", 600, "OutOfRange"),
])
def test_wheel_parameters_are_checked_over_0x0e5(name: str, value: int, error: str) -> None:
    from vimu.firmware_sim.protocol import ERROR_NAMES

    h = Harness()
    h.unlock()
    before = dict(h.node.config.raw)
    answer = h.request(name, write=True, **{name: value})
    assert ERROR_NAMES[answer["ErrorCode"]] == error
    if error != "Ack":
        assert h.node.config.raw == before


def test_the_ride_leans_with_the_wheel_speed_alone_and_not_without_any_speed() -> None:
    """GPS lost (the board without its receiver): the ECU's wheel speed gives ahrs the centripetal term; with
    wheel-source off it has no speed at all, and in the corners it reads a fraction of the lean."""
    out = {}
    for source in ("front", "off"):
        cfg = Config()
        cfg.set_raw("wheel-source", {"front": 1, "off": 0}[source])
        board = SensorBoard.default(np.random.default_rng(0))
        board.gps = None
        node = make_node(scenarios.make("ride"), "ahrs", config=cfg, board=board)
        out[source] = run(node, 120.0).metrics()
    assert out["front"]["roll_rms"] < 1.0 and out["front"]["roll_max"] < 3.0, out["front"]
    assert out["off"]["roll_rms"] > 5.0 and out["off"]["roll_max"] > 20.0, out["off"]


def test_a_steady_corner_is_not_a_rest() -> None:
    """A long steady corner holds its rates and its specific force as still as a rest: the bias must not learn the
    turn rate (it did: 28 deg of lean at 40 m/s turns at 7.4 deg/s, under the old 10 deg/s bound)."""
    for phi, v, speed in ((28 * DEG, 40.0, None), (8 * DEG, 40.0, 40.0)):
        psi_dot = G0 * math.tan(phi) / v
        f = Ahrs(None)
        w = np.array([0.0, psi_dot * math.sin(phi), psi_dot * math.cos(phi)]) * RAD
        for k in range(3000):
            f.step(ImuSample(k * DT, np.array([0.0, 0.0, -1.0 / math.cos(phi)]), w, 25.0, speed_ms=speed), DT)
        assert not f.at_rest
        assert max(abs(b) for b in f.bias) < 0.1 * DEG, (phi, f.bias)


def test_pil_host_sends_the_ecus_wheel_speed_frame_for_the_ride() -> None:
    from vimu.hil.pil import HostSensors

    cfg = Config()
    cfg.set_raw("wheel-id", 0x321)
    host = HostSensors(scenarios.make("ride"), cfg)
    wheel = [m for k in range(10) for m in host.step(k)[0] if m.arbitration_id == 0x321]
    assert len(wheel) == 5  # 50 Hz
    speed = FRAMES.message("ECU_WheelSpeed").decode(bytes(wheel[0].data))["WheelSpeedFront"]
    assert 60.0 < float(speed) < 200.0  # km/h: the ride starts at 25-35 m/s
    static = HostSensors(scenarios.make("static"), cfg)
    assert not [m for m in static.step(0)[0] if m.arbitration_id == 0x321]  # no wheels on a bench


def test_a_stored_configuration_with_both_ids_moved_loads(tmp_path: Path) -> None:
    """can-id 0x0EC covers 0x0F0, the default wheel-speed ID: with wheel-id moved first it is a valid pair, and the
    store must load it whatever order its keys come in (not call it corrupt and boot on defaults)."""
    from vimu.firmware_sim.store import NvStore

    h = Harness(store=NvStore(tmp_path / "ee.json"))
    h.unlock()
    assert h.request("CanBaseId", write=True, CanBaseId=0x0EC)["ErrorCode"] != 0  # 0x0F0 is in 0x0EC..0x0F3
    assert h.request("WheelSpeedId", write=True, WheelSpeedId=0x300)["ErrorCode"] == 0
    assert h.request("CanBaseId", write=True, CanBaseId=0x0EC)["ErrorCode"] == 0
    assert h.request("Save")["ErrorCode"] == 0
    loaded = NvStore(tmp_path / "ee.json").load()
    assert loaded.status == "ok", loaded.message
    assert loaded.config.raw["CanBaseId"] == 0x0EC and loaded.config.raw["WheelSpeedId"] == 0x300
    assert loaded.config.copy().raw == loaded.config.raw


def test_the_angle_frame_says_when_the_speed_is_taken_into_account(tmp_path: Path) -> None:
    """AngleSpeedAided (IMU_Angles bit 53): 1 while ahrs has a wheel speed, 0 when the frames stop (after the
    hold) and with the CF; an EKF with GPS fixes says 1."""
    from vimu.analysis.simulation import make_node as mk

    h = Harness(scenario=steady_turn(tmp_path)[0])
    h.unlock()
    assert h.request("FilterType", write=True, FilterType=4)["ErrorCode"] == 0

    def flags() -> list[int]:
        return [int(FRAMES.decode(m).signals["AngleSpeedAided"]) for m in h.sent if m.arbitration_id == 0x102]

    h.sent.clear()
    for k in range(100):
        if k % 2 == 0:
            h.node.inject(wheel_frame(108.0, 108.0))
        h.cycles(1)
    assert flags()[-90:] == [1] * 90
    h.sent.clear()
    h.cycles(150)  # no frames: held for 1 s, then not aided
    assert flags()[:90] == [1] * 90 and flags()[-40:] == [0] * 40
    node = mk(scenarios.make("ride"), "ekf-gps")
    node.run(cycles=1000)
    assert node.filter is not None and node.filter.speed_aided()
    node = mk(scenarios.make("ride"), "cf")
    node.run(cycles=100)
    assert node.filter is not None and not node.filter.speed_aided()
