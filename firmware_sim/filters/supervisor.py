"""The fallback of the thesis' section 4.1: with an EKF selected, a backup filter always runs beside it: by default
``ahrs`` (the best estimate without aiding), or the thesis' complementary filter (``ekf-backup cf``). The node
outputs the EKF's angles while the EKF is healthy, and the backup's (flagged ``fallback``) when

* its corrections have been missing for longer than ``timeout_s`` (a GPS outage beyond a short gap, a magnetometer
  disturbed for long: the EKF coasts on the gyro through shorter gaps), or
* its roll variance exceeds ``roll_var_max_deg2``;

and returns to the EKF as soon as a correction is accepted again and the variance is back under the bound.
"""
from __future__ import annotations

from dataclasses import replace

from firmware_sim.filters.base import Attitude, Filter, ImuSample
from firmware_sim.filters.ahrs import Ahrs
from firmware_sim.filters.complementary import ComplementaryFilter
from firmware_sim.filters.ekf import Ekf


class Supervised(Filter):
    def __init__(self, ekf: Ekf, backup: ComplementaryFilter | Ahrs, timeout_s: float = 5.0,
                 roll_var_max_deg2: float = 4.0) -> None:
        self.ekf = ekf
        self.backup = backup
        self.timeout_s = timeout_s
        self.roll_var_max_deg2 = roll_var_max_deg2
        self.name = ekf.name
        self.code = ekf.code
        self.fallback = False
        self.fallbacks = 0

    def reset(self, attitude: Attitude | None = None) -> None:
        self.ekf.reset(attitude)
        self.backup.reset(attitude)
        self.fallback = False

    def healthy(self, t: float) -> bool:
        e = self.ekf
        if not e.initialised or e.last_correction_t is None:
            return False
        return t - e.last_correction_t <= self.timeout_s and e.roll_variance_deg2() <= self.roll_var_max_deg2

    def step(self, sample: ImuSample, dt: float) -> Attitude:
        cf = self.backup.step(sample, dt)
        ekf = self.ekf.step(sample, dt)
        healthy = self.healthy(sample.t)
        if not healthy and not self.fallback:
            self.fallbacks += 1
            self.backup.set_yaw(ekf.yaw)  # carry the EKF's heading on (the CF has no reference of its own)
            cf = self.backup.output()
        self.fallback = not healthy
        return ekf if healthy else replace(cf, fallback=True)
