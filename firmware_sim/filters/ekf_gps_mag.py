"""``ekf-gps-mag``: beyond the thesis, both updates: GPS velocity at 10 Hz and the magnetometer at 100 Hz."""
from __future__ import annotations

from vimu.firmware_sim.filters.ekf import Ekf


class EkfGpsMag(Ekf):
    """The EKF with both updates, GPS velocity (10 Hz) and the magnetometer (100 Hz): beyond the thesis."""
    name = "ekf-gps-mag"
    code = 3
    use_gps = True
    use_mag = True
