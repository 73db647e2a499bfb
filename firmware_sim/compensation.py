"""The firmware's corrections of a cycle's readings: the temperature compensation curves (eqs. 3.14-3.15), the zero
offsets, the magnetometer's hard iron (thesis 3.8), and lag-comp's holding back of the GPS and magnetometer by the
BMI160's low-pass delay (in whole cycles), so that the filter sees one instant."""
from __future__ import annotations

from collections import deque

import numpy as np

from vimu.firmware_sim.config import Config
from vimu.firmware_sim.errors import ConfigError
from vimu.firmware_sim.samples import Readings

#: the zero command averages this many readings
ZERO_SAMPLES = 32
Vec = np.ndarray | None


class Compensation:
    """The corrections configured from the parameters (:meth:`configure`), applied by :meth:`apply`."""

    def __init__(self) -> None:
        self._zero_buf: deque[np.ndarray] = deque(maxlen=ZERO_SAMPLES)
        self._aiding: deque[tuple[np.ndarray | None, np.ndarray | None]] = deque()
        self.tc_active = False
        self.lag_comp = False

    def configure(self, cfg: Config, accel_range: int, gyro_range: int) -> None:
        self._tc6 = np.vstack((cfg.tc_polynomials("accel", accel_range), cfg.tc_polynomials("gyro", gyro_range)))
        self.tc_active = bool(np.any(self._tc6))
        self._zero6 = np.array(cfg.zero_accel + cfg.zero_gyro)
        self.lag_comp = bool(cfg.raw["LagCompensation"])
        self._mag_offset = np.array([cfg.value(f"mag-offset-{a}") for a in "xyz"], dtype=float)

    def clear(self, zero: bool = False) -> None:
        """Forget the aiding held back (a new mode) and, with ``zero``, the readings kept for zeroing (a boot)."""
        self._aiding.clear()
        if zero:
            self._zero_buf.clear()

    def apply(self, r: Readings, period_s: float) -> tuple[np.ndarray, Vec, Vec, Vec]:
        """[accel g, gyro deg/s] compensated, the hard-iron compensated magnetometer, and the magnetometer and GPS
        velocity the filter gets this cycle (held back by lag-comp)."""
        phys = r.imu6 if r.imu6 is not None else np.concatenate((r.accel_g, r.gyro_dps))
        if self.tc_active:  # eqs. 3.14-3.15: CompensatedValue(T) = SensorValue - Comp(T)
            temp = r.temp_c
            phys = phys - self._tc6 @ np.array([temp ** 3, temp ** 2, temp, 1.0])
        self._zero_buf.append(phys)
        mag = comp = None if r.mag_ut is None else r.mag_ut - self._mag_offset
        gps = r.gps_vel
        steps = int(round(r.delay_s / period_s)) if self.lag_comp and r.delay_s else 0
        if steps:
            self._aiding.append((mag, gps))
            mag, gps = (None, None) if len(self._aiding) <= steps else self._aiding.popleft()
        return phys - self._zero6, comp, mag, gps

    def zero_offsets(self) -> tuple[list[float], list[float]]:
        """The offsets that make the mean of the last readings (0, 0, -1 g) and 0 deg/s, in float32 as the board
        stores them (and as ZeroOffset reads them back)."""
        if len(self._zero_buf) < ZERO_SAMPLES:
            raise ConfigError(f"zero needs {ZERO_SAMPLES} samples, {len(self._zero_buf)} so far")
        mean = np.mean(np.array(self._zero_buf), axis=0)
        accel = [float(np.float32(v)) for v in mean[:3] - np.array([0.0, 0.0, -1.0])]
        return accel, [float(np.float32(v)) for v in mean[3:]]
