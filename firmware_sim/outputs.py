"""The transmit task's data frames: the readings the filter got (``IMU_Accel``, ``IMU_Gyro``), the angles
(``IMU_Angles``), the magnetometer compensated and raw (``IMU_Mag``, ``IMU_MagRaw``), each with its counter."""
from __future__ import annotations

import math

import can
import numpy as np

from vimu.firmware_sim.filters.base import Attitude, ImuSample
from vimu.firmware_sim.frames import Frames
from vimu.firmware_sim.sensors.bm1422 import FULL_SCALE_UT as MAG_FULL_SCALE_UT

#: IMU_Mag's range (uT): beyond it the frame says saturated
MAG_LIMIT_UT = 327.67


class DataFrames:
    """The data frames of one cycle, encoded through the DBC (``frames``: the node's, at its base ID)."""

    def __init__(self, frames: Frames) -> None:
        self.frames = frames
        self._angle_counter = self._mag_counter = 0

    def readings(self, s: ImuSample) -> list[can.Message]:
        ax, ay, az = s.accel_g.tolist()
        gx, gy, gz = s.gyro_dps.tolist()
        return [self.frames.encode("IMU_Accel", {"AccelX": ax, "AccelY": ay, "AccelZ": az}),
                self.frames.encode("IMU_Gyro", {"GyroX": gx, "GyroY": gy, "GyroZ": gz, "Temperature": s.temp_c})]

    def angles(self, a: Attitude, code: int, speed_aided: bool, stale: bool, late: bool) -> can.Message:
        """IMU_Angles; ``stale``: the inputs stopped coming (not valid), ``late``: this cycle's were not fresh."""
        self._angle_counter = (self._angle_counter + 1) & 0xFF
        return self.frames.encode("IMU_Angles", {
            "Roll": a.roll, "Pitch": a.pitch, "Yaw": a.yaw, "AngleFilter": code,
            "AngleValid": int(a.valid and not stale), "AngleFallback": int(a.fallback),
            "AngleSpeedAided": int(speed_aided), "AngleInputLate": int(late), "AngleCounter": self._angle_counter})

    def mag(self, raw: np.ndarray | None, comp: np.ndarray | None, field_norm: float) -> list[can.Message]:
        """IMU_Mag (hard-iron compensated; disturbed when its norm is off the field's by 20 %) and IMU_MagRaw; a
        cycle without a reading sends IMU_Mag not valid."""
        self._mag_counter = (self._mag_counter + 1) & 0xFF
        n = self._mag_counter
        if raw is None or comp is None:
            zero = {"MagX": 0.0, "MagY": 0.0, "MagZ": 0.0}
            return [self.frames.encode("IMU_Mag", {**zero, "MagValid": 0, "MagSaturated": 0, "MagDisturbed": 0,
                                                   "MagCounter": n})]
        mx, my, mz = comp.tolist()
        norm = math.sqrt(mx * mx + my * my + mz * mz)
        ref = field_norm
        rx, ry, rz = raw.tolist()
        return [self.frames.encode("IMU_Mag", {
                    "MagX": mx, "MagY": my, "MagZ": mz, "MagValid": 1,
                    "MagSaturated": int(max(abs(mx), abs(my), abs(mz)) > MAG_LIMIT_UT),
                    "MagDisturbed": int(ref > 0 and abs(norm - ref) > 0.2 * ref), "MagCounter": n}),
                self.frames.encode("IMU_MagRaw", {
                    "MagRawX": rx, "MagRawY": ry, "MagRawZ": rz,
                    "MagRawSaturated": int(max(abs(rx), abs(ry), abs(rz)) >= MAG_FULL_SCALE_UT),
                    "MagRawCounter": n})]
