"""The two-board setup of the thesis' section 3.6: the IMU board sends its readings (``--role sensor``), the STM32G4
board runs the filter on what it receives and sends the angles on its own base ID (``--role estimator``), coupled
only through CAN. Missing input frames are counted and flagged."""
from __future__ import annotations

import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from vimu.firmware_sim.clock import VirtualClock
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.node import Node
from vimu.firmware_sim.scenarios.sine import Sine
from vimu.firmware_sim.units import RAD
from vimu.tools import cli

FRAMES = Frames(0x200)


def _node(role: str, bus: can.BusABC | None = None, sink: list[can.Message] | None = None, seed: int = 1,
          mcu: str = "host", filter_code: int = 4) -> Node:
    """On the thesis' MIL sine without translation (the estimator has no speed to compensate a turn with, and
    neither has the single board here: no GPS)."""
    node = Node(VirtualClock(), port=bus, scenario=Sine(seed=seed, speed=0.0, surge_amp=0.0, heave_amp=0.0),
                seed=seed, role=role, sink=None if sink is None else sink.append, mcu=mcu)
    node.board.gps = None
    node.config.set("filter", filter_code)  # ahrs by default
    if role == "estimator":
        node.config.set_raw("can-id", 0x200)
    node.apply_config()
    return node


def test_the_estimator_on_the_sensor_boards_frames_tracks_like_the_single_board() -> None:
    """Over a virtual bus: the estimator's roll follows the truth as the single board's does, within what the CAN
    quantisation (0.001 g, 0.1 deg/s) costs; the cycle of latency is compensated; the sensor board sends no
    angles."""
    channel = f"two-boards-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as b1, can.Bus(interface="virtual", channel=channel) as b2, \
            can.Bus(interface="virtual", channel=channel) as spy:
        sensor, estimator = _node("sensor", b1), _node("estimator", b2)
        board = _node("board")
        truth, est, ref, ids = [], [], [], set()
        for _ in range(3000):
            sensor.run(cycles=1)
            estimator.run(cycles=1)
            board.run(cycles=1)
            assert sensor.sample is not None
            truth.append(sensor.scenario.sample(sensor.sample.t).euler[0] * RAD)
            est.append(estimator.attitude.roll)
            ref.append(board.attitude.roll)
            while (m := spy.recv(0.0)) is not None:
                ids.add(m.arbitration_id)
    truth_a, est_a, ref_a = (np.array(v[500:]) for v in (truth, est, ref))
    rms_est = float(np.sqrt(np.mean((est_a - truth_a) ** 2)))
    rms_ref = float(np.sqrt(np.mean((ref_a - truth_a) ** 2)))
    assert rms_est < 1.0 and abs(rms_est - rms_ref) < 0.02, (rms_est, rms_ref)
    # what is left between the two: the frames' quantisation; the cycle the frames waited is compensated (without:
    # 0.27 deg RMS at the sine's 38 deg/s)
    assert float(np.sqrt(np.mean((est_a - ref_a) ** 2))) < 0.05
    assert 0x102 not in ids and 0x202 in ids and 0x100 in ids and 0x200 not in ids  # angles only from the estimator
    assert estimator.remote is not None and estimator.remote.counters.missing <= 2


def test_the_stm32g4_estimator_runs_the_magnetometer_ekf_at_100_hz_where_the_dspic_cannot() -> None:
    """Section 3.6's move: ekf-mag on the dsPIC board stretches to 100 ms cycles; on the STM32G4 estimator, fed by
    the dsPIC sensor board's frames, it keeps 10 ms without an overrun."""
    channel = f"two-boards-{uuid.uuid4().hex}"
    with can.Bus(interface="virtual", channel=channel) as b1, can.Bus(interface="virtual", channel=channel) as b2:
        sensor = _node("sensor", b1, mcu="dspic33ep", filter_code=2)
        estimator = _node("estimator", b2, mcu="stm32g4", filter_code=2)
        single = _node("board", mcu="dspic33ep", filter_code=2)
        for _ in range(500):  # the two clocks in step: 5 s
            sensor.run(cycles=1)
            estimator.run(cycles=1)
        single.run(duration_s=5.0)
    for node in (sensor, estimator):
        periods = np.array(node.scheduler.stats.periods_ns) * 1e-6
        assert abs(float(np.median(periods)) - 10.0) < 0.01 and node.scheduler.stats.overruns == 0
    assert estimator.task_costs is not None and estimator.task_costs.last_ns["filter"] > 0
    assert estimator.remote is not None and estimator.remote.counters.missing <= 2
    # 100 ms with every magnetometer update taken (the static bench); on the sine some are rejected at the gate,
    # which costs less (no gain, no covariance update): 80-100 ms
    assert 75.0 < float(np.median(np.array(single.scheduler.stats.periods_ns) * 1e-6)) < 105.0


def test_missing_sensor_frames_are_counted_flagged_and_end_the_validity_after_three_cycles() -> None:
    sent: list[can.Message] = []
    sensor = _node("sensor", sink=sent)
    estimator_out: list[can.Message] = []
    estimator = _node("estimator", sink=estimator_out)
    flags = []
    for k in range(200):
        sent.clear()
        sensor.run(cycles=1)
        if not 100 <= k < 105:  # five cycles of the sensor board's frames lost
            for m in sent:
                estimator.inject(m)
        estimator_out.clear()
        estimator.run(cycles=1)
        if k == 0:  # the first frames are read at the end of the first cycle: nothing to filter yet, no angles
            assert not [m for m in estimator_out if m.arbitration_id == 0x202]
            flags.append((0, 0))
            continue
        (angles,) = [FRAMES.decode(m) for m in estimator_out if m.arbitration_id == 0x202]
        assert angles is not None
        flags.append((int(angles.signals["AngleInputLate"]), int(angles.signals["AngleValid"])))
    assert estimator.remote is not None and estimator.remote.counters.missing == 5
    # the frames of a cycle are used in the next one: the gap shows one cycle later
    assert flags[100] == (0, 1) and flags[101] == (1, 1) and flags[102] == (1, 1)
    assert flags[103] == (1, 0) and flags[105] == (1, 0)  # three in a row: not valid
    assert flags[106] == (0, 1) and all(f == (0, 1) for f in flags[106:])


def test_the_estimator_needs_a_base_id_of_its_own(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rc = cli.main(["run", "-i", "virtual", "-c", f"est-{uuid.uuid4().hex}", "--role", "estimator", "--duration",
                   "0.1", "--quiet", "--virtual-time", "--config-store", str(tmp_path / "ee.json")])
    err = capsys.readouterr().err
    assert rc == 2 and "overlaps the sensor board's 0x100" in err and "--set can-id=0x200" in err


def test_the_estimator_decodes_only_the_newest_frame_of_each_id() -> None:
    """Frames that a newer one of the same ID replaced before the cycle read them are never decoded (an estimator
    behind by a few cycles does not fall further behind); the newest wins; a frame too short for the DBC is
    rejected at once; a magnetometer frame that says MagValid 0 gives no reading."""
    from vimu.firmware_sim.sensors.remote import RemoteImu

    sensor = Frames()
    remote = RemoteImu()
    decoded: list[int] = []
    real = remote.frames.decode
    remote.frames.decode = lambda msg, **kw: (decoded.append(msg.arbitration_id), real(msg, **kw))[1]  # type: ignore[method-assign]
    for k in range(5):
        remote.accept(sensor.encode("IMU_Accel", {"AccelX": 0.1 * k, "AccelY": 0.0, "AccelZ": -1.0}))
    remote.accept(sensor.encode("IMU_Gyro", {"GyroX": 1.0, "GyroY": 0.0, "GyroZ": 0.0, "Temperature": 30.0}))
    remote.accept(can.Message(arbitration_id=sensor.frame_id("IMU_Gyro"), data=b"\x01\x02", is_extended_id=False))
    remote.accept(sensor.encode("IMU_Mag", {"MagX": 20.0, "MagY": 0.0, "MagZ": 40.0, "MagValid": 0, "MagSaturated": 0,
                                           "MagDisturbed": 0, "MagCounter": 1}))
    readings, fresh = remote.readings()
    assert fresh and readings is not None
    assert readings.accel_g[0] == pytest.approx(0.4) and readings.gyro_dps[0] == pytest.approx(1.0)
    assert readings.mag_ut is None
    assert sorted(decoded) == sorted([0x100, 0x101, sensor.frame_id("IMU_Mag")])
    assert remote.counters.rejected == 1 and remote.counters.frames == 7
    _, fresh = remote.readings()  # nothing new: the last readings, not fresh
    assert not fresh and remote.counters.missing == 1
