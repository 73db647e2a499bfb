"""Readings from the bus: the processor-in-the-loop inputs (thesis sections 4.2.3 and 4.3.3).

In a PIL mode the read-sensors task does not read the chips: the host runs the simulation and sends, every step,
what the board's sensors would have delivered, and the task takes the readings from those frames instead. Everything
downstream (compensation, the filter, the CAN task) is the same code as with the sensors.

The encoding is the sensors' own registers, what the MCU's drivers read: the BMI160's int16 accelerometer and
gyroscope registers at the configured ranges (16384 ... 2048 LSB/g, 262.4 ... 16.4 LSB/(deg/s)) and its temperature
register (1/512 K per LSB, 0 = 23 degC), the BM1422's int16 registers (0.042 uT/LSB). The node converts them with its
driver's constants (:func:`vimu.firmware_sim.sensors.bmi160.registers_to_physical`), so the PIL path exercises the
firmware's own conversion, each sensor fits one 8-byte frame, and nothing is lost that the real sensor would have
delivered. The GPS velocity travels in 0.01 m/s (the receiver's mm/s rounded; an order below its noise). The host's
reference decodes the very same integers, so the frame encoding adds nothing to the node-vs-reference comparison.

Frames (``dbc/vimu.dbc``, fixed IDs 0x7F1-0x7F5): ``PIL_Accel``, ``PIL_Gyro``, ``PIL_Mag``, ``PIL_Gps`` (each with
the low byte of its step), then ``PIL_Step`` (the step counter, its dt, the die temperature). A register of -32768
(0x8000) is no valid sample: the frame is rejected and counted, and the step's sensor is unreadable (its last
sample is used, and the node counts a failed read of it, as of the chip's); +-32767 is a saturated sample (used,
flagged).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import can
import numpy as np
from cantools.database.errors import DecodeError

from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.sensors.bm1422 import UT_PER_LSB
from vimu.firmware_sim.sensors.bmi160 import TEMP_LSB_PER_K, TEMP_ZERO_C, registers_to_physical
from vimu.firmware_sim.samples import Readings

MODES = {"normal": 0, "pil-lockstep": 1, "pil-realtime": 2}
NORMAL, LOCKSTEP, REALTIME = 0, 1, 2
#: PilInputsFresh / the input frames: which bit each input is
INPUT_BITS = {"PIL_Accel": 1, "PIL_Gyro": 2, "PIL_Mag": 4, "PIL_Gps": 8}
GYRO_RANGE_CODES = (125, 250, 500, 1000, 2000)
INVALID_LSB = -32768
SATURATED_LSB = 32767
_PREFIX = {"PIL_Accel": "PilAccel", "PIL_Gyro": "PilGyro", "PIL_Mag": "PilMag"}
#: the sensor whose read an input of no sample stands for (the names of the read-error fault's targets)
SENSOR_OF = {"PIL_Accel": "imu", "PIL_Gyro": "imu", "PIL_Mag": "mag"}
#: the PIL_State flags a host keeps per step, one bit each (``vimu.hil.pilresult.PilResult.flags``)
VALID, FALLBACK, STALE, SATURATED, STEP_LOST = 1, 2, 4, 8, 16
FLAG_BITS = {"valid": VALID, "fallback": FALLBACK, "stale": STALE, "saturated": SATURATED, "step_lost": STEP_LOST}


def state_bits(signals: dict[str, Any]) -> int:
    """A decoded PIL_State's flags as :data:`FLAG_BITS`."""
    return (int(signals["PilValid"]) | int(signals["PilFallback"]) << 1 | int(signals["PilInputStale"]) << 2
            | int(signals["PilInputSaturated"]) << 3 | int(signals["PilStepLost"]) << 4)


@dataclass
class PilCounters:
    """A PIL session's counts as PIL_Status reports them: steps run, lost, repeated, late inputs, rejected frames."""
    steps: int = 0
    #: the step counter jumped: steps that never arrived
    lost: int = 0
    #: a step that arrived twice (run once)
    repeated: int = 0
    #: lockstep: an input of this step missing (the previous one used); real time: a cycle without a fresh step
    late: int = 0
    #: real time: steps that arrived but were superseded before a cycle used them
    skipped: int = 0
    #: wrong length, invalid register values, inputs at another range than the node's
    rejected: int = 0
    #: PIL frames while in normal mode
    ignored: int = 0

    def total_rejected(self) -> int:
        """What the status frame's PilFramesRejected counts: rejected and ignored frames."""
        return self.rejected + self.ignored


@dataclass
class StepFrame:
    """One decoded PIL_Step: its counter, the step's dt (ns) and the BMI160 temperature register."""
    counter: int
    dt_ns: int
    temp_lsb: int


@dataclass
class _Input:
    values: Any
    step_low: int
    fresh: bool = True  # not used by a cycle yet (real time)


@dataclass
class PilInputs:
    """The latest PIL input frames of each kind, decoded through the DBC, and the readings of a step."""

    frames: Frames
    counters: PilCounters = field(default_factory=PilCounters)

    def __post_init__(self) -> None:
        self._latest: dict[str, _Input] = {}
        self._temp_lsb = int(round((25.0 - TEMP_ZERO_C) * TEMP_LSB_PER_K))  # until a step says otherwise
        self._pending_step: StepFrame | None = None
        self.last_flags: dict[str, int] = {}
        #: real time: the counter of the step the last cycle used (the state frame echoes it); None before the first
        self.used_counter: int | None = None
        #: inputs of no sample (a register of -32768) not superseded yet: the low byte of their step
        self._no_sample: dict[str, int] = {}
        #: the sensors the last cycle's readings could not read (``imu``, ``mag``): their last samples were used
        self.unreadable: frozenset[str] = frozenset()

    def reset(self) -> None:
        self._latest.clear()
        self._no_sample.clear()
        self.unreadable = frozenset()
        self._pending_step = None
        self.used_counter = None

    # --- frames -------------------------------------------------------------------------------------------
    def accept(self, msg: can.Message, accel_range: int, gyro_range: int) -> bool:
        """Take an input frame (True), or count it rejected: wrong length, invalid registers, another range."""
        try:
            d = self.frames.decode(msg, decode_choices=False)
        except DecodeError:  # wrong length
            self.counters.rejected += 1
            return False
        if d is None or d.name not in INPUT_BITS:
            return False
        s = d.signals
        if d.name == "PIL_Gps":
            vel = (float(s["PilVelN"]), float(s["PilVelE"]), float(s["PilVelD"]))
            if s["PilGpsValid"] and min(vel) <= -327.68:
                self.counters.rejected += 1
                return False
            self._latest[d.name] = _Input(vel if s["PilGpsValid"] else None, int(s["PilGpsStep"]))
            return True
        prefix = _PREFIX[d.name]
        lsb = (int(s[prefix + "X"]), int(s[prefix + "Y"]), int(s[prefix + "Z"]))
        if INVALID_LSB in lsb:
            self.counters.rejected += 1
            self._no_sample[d.name] = int(s[f"{prefix}Step"])
            return False
        if d.name == "PIL_Accel" and int(s["PilAccelRange"]) != accel_range:
            self.counters.rejected += 1
            return False
        if d.name == "PIL_Gyro" and GYRO_RANGE_CODES[min(int(s["PilGyroRange"]), 4)] != gyro_range:
            self.counters.rejected += 1
            return False
        self._latest[d.name] = _Input(lsb, int(s[f"{prefix}Step"]))
        self._no_sample.pop(d.name, None)
        return True

    def step(self, msg: can.Message) -> StepFrame | None:
        """The step frame decoded, or None (counted rejected) when it cannot be."""
        try:
            d = self.frames.decode(msg, decode_choices=False)
        except DecodeError:  # wrong length
            self.counters.rejected += 1
            return None
        if d is None or d.name != "PIL_Step":
            return None
        dt_ns = int(round(float(d.signals["PilDt"]) * 1e9))
        if dt_ns <= 0:
            self.counters.rejected += 1
            return None
        return StepFrame(int(d.signals["PilStep"]), dt_ns, int(d.signals["PilTemp"]))

    def note_step(self, step: StepFrame) -> None:
        """Real time: a step arrived; the next cycle uses the newest one (a step not used before the next is
        superseded: skipped)."""
        if self._pending_step is not None:
            self.counters.skipped += 1
        self._pending_step = step
        self.counters.steps += 1

    # --- readings -----------------------------------------------------------------------------------------
    def readings_lockstep(self, step: StepFrame, accel_range: int, gyro_range: int) -> Readings | None:
        """The readings of the cycle of ``step``: its inputs (matched by the low byte of its counter). An
        accelerometer or gyroscope input of another step is late: the last one received is used and the cycle is
        flagged stale. The magnetometer and the GPS count only when they belong to the step."""
        self._temp_lsb = step.temp_lsb
        low = step.counter & 0xFF
        return self._readings(accel_range, gyro_range, lambda inp: inp.step_low == low and inp.fresh)

    def readings_realtime(self, accel_range: int, gyro_range: int) -> Readings | None:
        """The readings of a cycle on the node's own tick: the newest inputs, the magnetometer and the GPS once
        each. A cycle without a new step is late (the last readings are used again). None before the first
        step: there are no readings yet, and the filter waits."""
        step, self._pending_step = self._pending_step, None
        if step is None and self.used_counter is None:
            return None
        if step is None:
            self.counters.late += 1
        else:
            self._temp_lsb = step.temp_lsb
            self.used_counter = step.counter
        return self._readings(accel_range, gyro_range, lambda inp: inp.fresh, late_counted=step is None)

    def _readings(self, accel_range: int, gyro_range: int, is_fresh: Any, late_counted: bool = False
                  ) -> Readings | None:
        self.unreadable = frozenset(SENSOR_OF[name] for name, low in self._no_sample.items()
                                    if is_fresh(_Input(None, low)))  # this cycle's input was no sample
        self._no_sample.clear()
        if "PIL_Accel" not in self._latest or "PIL_Gyro" not in self._latest:
            self.counters.late += 1  # a step with no accelerometer or gyroscope reading ever: nothing to filter
            self.last_flags = {"fresh": 0, "stale": 1, "saturated": 0}
            return None
        fresh = 0
        stale = False
        imu = []
        for name in ("PIL_Accel", "PIL_Gyro"):
            inp = self._latest.get(name)
            if inp is None:
                imu.append((0, 0, 0))
                stale = True
                continue
            if is_fresh(inp):
                fresh |= INPUT_BITS[name]
            else:
                stale = True
            inp.fresh = False
            imu.append(inp.values)
        if stale and not late_counted:
            self.counters.late += 1
        mag = gps = None
        for name in ("PIL_Mag", "PIL_Gps"):
            inp = self._latest.get(name)
            if inp is None or not is_fresh(inp):
                continue
            inp.fresh = False
            if inp.values is None:  # a GPS frame saying: no fix this step
                continue
            fresh |= INPUT_BITS[name]
            if name == "PIL_Mag":
                mag = np.asarray(inp.values, dtype=float) * UT_PER_LSB
            else:
                gps = np.asarray(inp.values, dtype=float)
        accel_lsb, gyro_lsb = imu
        saturated = max(max(accel_lsb), -min(accel_lsb), max(gyro_lsb), -min(gyro_lsb)) >= SATURATED_LSB
        phys = registers_to_physical(accel_lsb, gyro_lsb, accel_range, gyro_range)
        temp = TEMP_ZERO_C + self._temp_lsb / TEMP_LSB_PER_K
        self.last_flags = {"fresh": fresh, "stale": int(stale or late_counted), "saturated": int(saturated)}
        return Readings(phys[:3], phys[3:], temp, mag, gps, saturated, imu6=phys)
