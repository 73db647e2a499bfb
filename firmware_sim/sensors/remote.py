"""The sensors of another board, read from the bus: the two-board setup of the thesis' section 3.6, where the IMU
board (``vimu run --role sensor``) reads its chips and sends ``IMU_Accel``, ``IMU_Gyro`` and ``IMU_Mag`` every 10 ms,
and the STM32G4 demo board (``--role estimator``) runs the filter on what it receives and sends the angles on its
own base ID.

What the estimator gets is what the frames carry: 0.001 g, 0.1 deg/s, 0.1 degC, 0.01 uT (the CAN quantisation),
one cycle late (the CAN task of the estimator empties its RX FIFO at the end of a cycle; the next cycle's filter
uses the frames). A cycle without a fresh accelerometer and gyro frame (a frame lost, the two boards' 10 ms ticks
beating against each other) counts as **missing**: the filter runs on the last readings, flagged
(``IMU_Angles.AngleInputLate``); after ``STALE_CYCLES`` such cycles in a row the angles are not valid any more,
until frames come again.
"""
from __future__ import annotations

from dataclasses import dataclass

import can
import numpy as np

from vimu.firmware_sim.frames import DBC_BASE_ID, Frames
from vimu.firmware_sim.samples import Readings

#: missing cycles in a row after which the estimator's angles are no longer valid
STALE_CYCLES = 3
NAMES = ("IMU_Accel", "IMU_Gyro", "IMU_Mag")


@dataclass
class RemoteCounters:
    """The estimator's counts of the sensor board's frames: received, cycles without fresh ones, rejected."""
    frames: int = 0
    #: cycles without a fresh accelerometer and gyro frame
    missing: int = 0
    #: frames that did not decode (a wrong length)
    rejected: int = 0


class RemoteImu:
    """The latest readings of the sensor board at ``base_id``, from its frames."""

    def __init__(self, base_id: int = DBC_BASE_ID) -> None:
        self.frames = Frames(base_id)
        self.ids = {self.frames.frame_id(n): n for n in NAMES}
        self._lengths = {n: self.frames.message(n).length for n in NAMES}
        self.counters = RemoteCounters()
        self.reset()

    def reset(self) -> None:
        self._accel: np.ndarray | None = None
        self._gyro: np.ndarray | None = None
        self._temp = 25.0
        self._mag: np.ndarray | None = None
        #: the newest frame of each ID since the last cycle, decoded when the cycle reads it
        self._latest: dict[str, can.Message] = {}
        self.missing_run = 0

    def accept(self, msg: can.Message) -> None:
        """One received frame of the sensor board (others are ignored). Only the newest of each ID is decoded, when
        the cycle reads it: a frame that a newer one replaced before the filter ran costs no decode (the
        estimator behind by a few cycles does not fall further behind decoding frames it would not use). A frame
        shorter than the DBC's is rejected here, as it would fail to decode."""
        name = self.ids.get(msg.arbitration_id)
        if name is None or msg.is_remote_frame or msg.is_extended_id:
            return
        if len(msg.data) < self._lengths[name]:
            self.counters.rejected += 1
            return
        self.counters.frames += 1
        self._latest[name] = msg

    def _decode_latest(self) -> set[str]:
        """The newest frames into the readings; the names of the frames that came since the last cycle."""
        fresh = set(self._latest)
        for name, msg in self._latest.items():
            d = self.frames.decode(msg, decode_choices=False)
            if d is None:
                continue
            s = d.signals
            if name == "IMU_Accel":
                self._accel = np.array([s["AccelX"], s["AccelY"], s["AccelZ"]], dtype=float)
            elif name == "IMU_Gyro":
                self._gyro = np.array([s["GyroX"], s["GyroY"], s["GyroZ"]], dtype=float)
                self._temp = float(s["Temperature"])
            elif int(s["MagValid"]):
                self._mag = np.array([s["MagX"], s["MagY"], s["MagZ"]], dtype=float)
            else:
                fresh.discard(name)
        self._latest.clear()
        return fresh

    def readings(self) -> tuple[Readings | None, bool]:
        """This cycle's readings (None before the first accelerometer and gyro frames) and whether they are fresh;
        a magnetometer reading only when a valid frame of it came since the last cycle."""
        came = self._decode_latest()
        if self._accel is None or self._gyro is None:
            return None, False
        fresh = {"IMU_Accel", "IMU_Gyro"} <= came
        if fresh:
            self.missing_run = 0
        else:
            self.counters.missing += 1
            self.missing_run += 1
        mag = self._mag if "IMU_Mag" in came else None
        return Readings(self._accel.copy(), self._gyro.copy(), self._temp, None if mag is None else mag.copy()), fresh

    @property
    def stale(self) -> bool:
        return self.missing_run >= STALE_CYCLES
