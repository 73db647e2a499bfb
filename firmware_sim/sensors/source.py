"""Where the read-sensors task takes a cycle's readings from: one interface, :class:`ReadingSource`, chosen when the
node is built (and swapped when SIM_Mode/0x0E5 enters or leaves a PIL mode).

- :class:`ChipSource`: the chips on the board (BMI160, BM1422, GPS, wheels) driven by a scenario's motion; in HIL
  the motion is the rig's (:class:`~vimu.firmware_sim.scenarios.rig.RigMotion`).
- :class:`RecordingSource`: a telemetry recording stands for the chips' reads.
- :class:`PilSource`: the PIL host's input frames (pil-lockstep: the step being run; pil-realtime: the newest).
- :class:`RemoteSource`: the sensor board's frames (the estimator role).

Nothing downstream knows which: the checks (stuck, saturated, GPS fix), the compensation and the filter run on
whatever a source gave.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol
from collections.abc import Callable

from vimu.firmware_sim.faults import FaultPlan
from vimu.firmware_sim.mcu import CycleInputs
from vimu.firmware_sim.samples import Readings, Truth
from vimu.firmware_sim.scenarios import Scenario
from vimu.firmware_sim.sensors.board import SensorBoard, clip_to_ranges
from vimu.firmware_sim.sensors.pil import PilInputs, StepFrame
from vimu.firmware_sim.sensors.remote import RemoteImu

#: after an overrun, at most this many unread BMI160 samples run through its low-pass model (1 s at 50 Hz)
MAX_UNREAD_SAMPLES = 50


@dataclass
class Request:
    """What the read task asks of a source: the task's time ``t`` (s; in pil-lockstep the steps'), the cycle's
    period, the BMI160's configured ranges and low-pass delay, the fault plan (the board's surroundings)."""

    t: float
    period_s: float
    accel_range: int
    gyro_range: int
    delay_s: float
    faults: FaultPlan
    inputs: CycleInputs = field(default_factory=CycleInputs)


@dataclass
class Taken:
    """A cycle's readings, the truth the chips saw (None unless modelled), the sensors the source could not read
    (their last samples kept), and whether the readings are late (the estimator's: no fresh frame)."""

    readings: Readings
    truth: Truth | None = None
    unreadable: frozenset[str] = frozenset()
    late: bool = False


class ReadingSource(Protocol):
    """Where readings come from. ``watched``: the rates the filter integrates are checked (the chips' and the PIL
    host's, which stand for them; not a recording's nor the sensor board's); ``expects_gps``: a fix should come
    (IMU_Health.GpsLost)."""

    watched: bool
    expects_gps: bool

    def read(self, req: Request) -> Taken | None:
        """This cycle's readings, or None when there are none yet (the filter waits)."""
        ...

    def reset(self) -> None:
        """Start afresh (a new mode: the clock may start again)."""
        ...


class ChipSource:
    """The chips read on the scenario's motion (or the rig's, in HIL). After an overrun the BMI160's low-pass runs
    on the samples it took meanwhile; motion faster than the loop's Nyquist is averaged over the cycle."""

    watched = True

    def __init__(self, scenario: Scenario, board: SensorBoard) -> None:
        self.scenario, self.board = scenario, board
        self.expects_gps = board.gps is not None
        self._last_read_t: float | None = None

    def reset(self) -> None:
        self._last_read_t = None

    def read(self, req: Request) -> Taken:
        sc, t, period = self.scenario, req.t, req.period_s
        last = self._last_read_t
        if last is not None and t - last > 1.5 * period:
            # the BMI160 went on sampling at its output data rate; the firmware reads the latest (no FIFO)
            missed = min(MAX_UNREAD_SAMPLES, int(round((t - last) / period)) - 1)
            for i in range(1, missed + 1):
                self.board.imu.track(sc.sample(last + i * (t - last) / (missed + 1)))
        self._last_read_t = t
        if sc.bandwidth_hz is not None and sc.bandwidth_hz * period > 0.5:  # faster than the loop's Nyquist
            truth = sc.sample_mean(t - period, t, min(32, int(math.ceil(2.0 * sc.bandwidth_hz * period))))
        else:
            truth = sc.sample(t)
        if req.faults.active:
            truth = req.faults.truth(truth)  # temp-step: the board's surroundings
        r = self.board.read(truth, wheels=sc.wheels)
        req.inputs.imu, req.inputs.mag = True, r.mag_ut is not None
        if r.gps_vel is not None:  # the external GPS's velocity frame
            req.inputs.rx_frames += 1
        return Taken(r, truth)


class RecordingSource:
    """A recording's readings, as the BMI160 would deliver them at its configured ranges."""

    watched, expects_gps = False, False

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario

    def reset(self) -> None:
        pass

    def read(self, req: Request) -> Taken:
        r = clip_to_ranges(self.scenario.readings(req.t), req.accel_range, req.gyro_range)
        req.inputs.imu, req.inputs.mag = True, r.mag_ut is not None
        return Taken(r)


class PilSource:
    """The PIL host's input frames. ``step`` gives the step being run (pil-lockstep); without it (pil-realtime)
    ``receive`` empties the RX FIFO first and the newest inputs are used."""

    watched, expects_gps = True, False

    def __init__(self, pil: PilInputs, step: Callable[[], StepFrame | None] | None = None,
                 receive: Callable[[], None] | None = None) -> None:
        self.pil, self._step, self._receive = pil, step, receive

    def reset(self) -> None:
        self.pil.reset()

    def read(self, req: Request) -> Taken | None:
        if self._step is not None:
            step = self._step()
            assert step is not None, "a lockstep cycle runs for a step"
            r = self.pil.readings_lockstep(step, req.accel_range, req.gyro_range)
        else:
            if self._receive is not None:
                self._receive()  # the RX FIFO: the inputs that arrived since the last cycle
            r = self.pil.readings_realtime(req.accel_range, req.gyro_range)
        if r is None:
            return None
        r.delay_s = req.delay_s  # the firmware knows its own low-pass
        return Taken(r, unreadable=self.pil.unreadable)


class RemoteSource:
    """The sensor board's frames (the estimator): as old as the sensor board's low-pass (configured alike) and the
    cycle they waited in the RX FIFO; lag-comp advances the angles by that."""

    watched, expects_gps = False, False

    def __init__(self, remote: RemoteImu) -> None:
        self.remote = remote

    def reset(self) -> None:
        pass

    def read(self, req: Request) -> Taken | None:
        r, fresh = self.remote.readings()
        if r is None:
            return None
        r.delay_s = req.delay_s + req.period_s
        return Taken(r, late=not fresh)


def source_for(scenario: Scenario, board: SensorBoard, remote: RemoteImu | None) -> ReadingSource:
    """The source of a role's normal mode: the sensor board's frames (the estimator), a recording, or the chips."""
    if remote is not None:
        return RemoteSource(remote)
    return RecordingSource(scenario) if scenario.recorded else ChipSource(scenario, board)
