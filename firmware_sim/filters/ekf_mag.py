"""``ekf-mag``: the thesis' IMU + magnetometer EKF (sections 2.3, 3.3.2): prediction and the magnetometer update
``h = R(Theta) m`` (eq. 2.3) every cycle at 100 Hz. As built in the thesis it has no velocity measurement, so the
accelerometer never reaches the attitude (the velocities are unobservable, thesis 2.4), and a single field vector
leaves the rotation about it unobservable."""
from __future__ import annotations

from firmware_sim.filters.ekf import Ekf


class EkfMag(Ekf):
    name = "ekf-mag"
    code = 2
    use_mag = True
