"""The chips the read-sensors task talks to: BMI160 (SPI), BM1422 magnetometer (I2C), and the GPS receiver."""
from __future__ import annotations

from types import SimpleNamespace

import numpy as np

from vimu.firmware_sim.samples import Readings, Truth
from vimu.firmware_sim.sensors.bm1422 import Bm1422
from vimu.firmware_sim.sensors.bmi160 import Bmi160, Bmi160Noise, full_scale
from vimu.firmware_sim.sensors.gps import BusGps, Gps
from vimu.firmware_sim.sensors.wheel import WheelSpeed


class SensorBoard:
    """The board's sensors for one cycle: the BMI160, and when fitted the magnetometer, the GPS and the wheel speeds;
    ``read`` turns the motion's truth into their readings."""
    def __init__(self, rng: np.random.Generator, noise: Bmi160Noise | None = None, mag: Bm1422 | None = None,
                 gps: Gps | BusGps | None = None, wheels: WheelSpeed | None = None) -> None:
        self.imu = Bmi160(rng, noise if noise is not None else Bmi160Noise())
        self.mag = mag
        self.gps = gps
        #: the bike's wheel-speed sensors as the ECU reports them (read for a scenario on wheels)
        self.wheels = wheels

    @classmethod
    def default(cls, rng: np.random.Generator, noise: Bmi160Noise | None = None, gps_sigma: float = 0.1,
                mag_sigma: float = 0.3, field_ned: np.ndarray | None = None,
                hard_iron: np.ndarray | None = None, gps_lean_degraded: bool = False,
                soft_iron: np.ndarray | None = None) -> SensorBoard:
        """The board with the Magneto 7 click and an external 10 Hz GPS; ``noise=Bmi160Noise.none()`` and zero
        sigmas give ideal sensors (still quantised). ``hard_iron`` (uT) and ``soft_iron`` (3x3) are the
        magnetometer's iron (default none)."""
        board = cls(rng, noise)
        kw = {} if field_ned is None else {"field_ned": np.asarray(field_ned, dtype=float)}
        if soft_iron is not None:
            kw["soft_iron"] = np.asarray(soft_iron, dtype=float).reshape(3, 3)
        board.mag = Bm1422(rng, hard_iron=np.zeros(3) if hard_iron is None else np.asarray(hard_iron, float),
                           white_ut=mag_sigma, **kw)  # type: ignore[arg-type]
        ideal = noise == Bmi160Noise.none()
        # a stream of its own (spawned: the board's other draws stay as they were without wheels)
        board.wheels = WheelSpeed(rng.spawn(1)[0], scale_sigma=0.0 if ideal else 0.005,
                                  noise_ms=0.0 if ideal else 0.02)
        # the GPS receiver, a device of its own, on its own stream too (spawned after the wheels': gps.gps_stream,
        # the stream a GPS node on the bus draws with the same seed)
        board.gps = Gps(rng.spawn(1)[0], vel_sigma=gps_sigma, lean_degraded=gps_lean_degraded)
        return board

    def use_kernels(self, k: SimpleNamespace) -> None:
        """The chips' compiled models from now on (the kernels compiled in the background)."""
        self.imu.use_kernels(k)
        if self.mag is not None:
            self.mag.use_kernels(k)

    def read(self, truth: Truth, wheels: bool = False) -> Readings:
        """One cycle's readings; ``wheels``: the scenario is a vehicle on wheels (its ECU's wheel speeds too)."""
        phys, temp_c, saturated = self.imu.read_physical(truth)
        return Readings(
            accel_g=phys[:3], gyro_dps=phys[3:], temp_c=temp_c,
            mag_ut=self.mag.read(truth) if self.mag is not None else None,
            gps_vel=self.gps.read(truth) if self.gps is not None else None,
            saturated=saturated, imu6=phys, delay_s=self.imu.gyro_delay_s,
            wheels_ms=self.wheels.read(truth) if wheels and self.wheels is not None else None)


def clip_to_ranges(r: Readings, accel_range: int, gyro_range: int) -> Readings:
    """A recording's readings as the board's BMI160 would deliver them at its configured ranges: what lies beyond
    full scale is clipped (and the cycle flagged saturated). A hand-held or track recording may need 16 g and
    2000 deg/s (``vimu config set accel-range 16g``, ``gyro-range 2000``)."""
    fa, fg = full_scale(accel_range, gyro_range)
    a, g = r.accel_g, r.gyro_dps
    if float(np.max(np.abs(a))) <= fa and float(np.max(np.abs(g))) <= fg:
        return r
    r.accel_g = np.clip(a, -fa, fa)
    r.gyro_dps = np.clip(g, -fg, fg)
    r.imu6 = None
    r.saturated = True
    return r
