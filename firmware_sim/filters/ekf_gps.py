"""``ekf-gps``: the thesis' IMU + GPS EKF (sections 2.3, 3.3.1), multi-rate: the prediction runs every cycle at
the IMU rate, the velocity update (eqs. 3.8-3.12 with H = [I 0]) only on the cycles where a 10 Hz fix arrives.
Yaw starts from the GPS course once the bike moves faster than 3 m/s."""
from __future__ import annotations

from vimu.firmware_sim.filters.ekf import Ekf


class EkfGps(Ekf):
    """The IMU + GPS EKF (thesis 3.3.1): the velocity update on the cycles a fix arrives; no magnetometer."""
    name = "ekf-gps"
    code = 1
    use_gps = True
