"""``ekf-mag``: the thesis' IMU + magnetometer EKF (sections 2.3, 3.3.2): prediction and the magnetometer update
``h = R(Theta) m`` (eq. 2.3) every cycle at 100 Hz. As built in the thesis it has no velocity measurement, so the
accelerometer never reaches the attitude (the velocities are unobservable, thesis 2.4), and a single field vector
leaves the rotation about it unobservable (:func:`vimu.firmware_sim.filters.ekf.field_null_axis`), a rotation that tilts
the vertical by ``|m_h| / |m|`` of its angle (0.51 at Bologna): the inclination comes from nothing but the prior and
the gyro. ``vimu observability --setup imu-mag`` finds the same axis numerically. By default (``ekf-fallback
observability``) the node therefore outputs its backup (ahrs), flagged, from the start and for good; ``ekf-fallback
thesis`` (with ``ekf-backup cf``) reproduces the thesis' section 4.1, where it returns to this EKF whenever its roll
variance is under ``ekf-roll-var-max``."""
from __future__ import annotations

from vimu.firmware_sim.filters.ekf import Ekf


class EkfMag(Ekf):
    """The IMU + magnetometer EKF (thesis 3.3.2): the update h = R(Theta) m (eq. 2.3) every cycle; no GPS."""
    name = "ekf-mag"
    code = 2
    use_mag = True
