"""Attitude filters, one module each, behind one interface (:class:`vimu.firmware_sim.filters.base.Filter`).

Codes are the DBC's FilterType / AngleFilter values. An EKF runs supervised, with a backup filter (``ekf-backup``: ahrs,
or the thesis' CF) that the node outputs when the EKF is unhealthy (``ekf-fallback``: the thesis' rule of 4.1, or
by default also while it cannot observe the inclination; :mod:`vimu.firmware_sim.filters.supervisor`).

Every filter computes in one precision, ``make(..., dtype=)``: float64 (the host) or float32 (the MCU's single
precision, :mod:`vimu.firmware_sim.filters.arith`); ``Filter.work()`` says what the last step computed (the MCU cost
model's input, :class:`vimu.firmware_sim.filters.base.Work`).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vimu.firmware_sim.filters.base import Attitude, Filter, ImuSample, Settings, Work

__all__ = ["Attitude", "Filter", "ImuSample", "Work", "CODES", "available", "make"]

CODES = {"cf": 0, "ekf-gps": 1, "ekf-mag": 2, "ekf-gps-mag": 3, "ahrs": 4}
NAMES = {v: k for k, v in CODES.items()}


def available() -> dict[int, str]:
    """Filter codes this firmware implements."""
    return dict(NAMES)


def make(code: int, config: Settings, dtype: Any = np.float64) -> Filter:
    """The filter ``code`` with its options from ``config`` (``Config()`` for the defaults; the configuration is
    passed in, not imported: the filters sit below the configuration, which checks its codes with :func:`available`).
    ``dtype``: the arithmetic of the filter step, ``np.float64`` (the host) or ``np.float32`` (the MCU's single
    precision: state, covariance, noise and every operation; an EKF's backup too)."""
    import math

    from vimu.firmware_sim.filters.complementary import ComplementaryFilter
    from vimu.firmware_sim.units import DEG, G0

    cfg = config
    cf = ComplementaryFilter(alpha=float(cfg.value("cf-alpha")), dtype=dtype)
    if code == 0:
        return cf
    if code == 4:
        from vimu.firmware_sim.filters.ahrs import Ahrs

        ref = (float(cfg.value("mag-field-n")), float(cfg.value("mag-field-e")), float(cfg.value("mag-field-d")))
        return Ahrs(ref if any(ref) else None, dtype=dtype)
    from vimu.firmware_sim.filters.ekf import EkfNoise
    from vimu.firmware_sim.filters.ekf_gps import EkfGps
    from vimu.firmware_sim.filters.ekf_gps_mag import EkfGpsMag
    from vimu.firmware_sim.filters.ekf_mag import EkfMag
    from vimu.firmware_sim.filters.supervisor import RULES, Supervised

    classes = {1: EkfGps, 2: EkfMag, 3: EkfGpsMag}
    if code not in classes:
        raise ValueError(f"filter code {code} is not implemented")
    noise = EkfNoise(accel_ms2=float(cfg.value("ekf-accel-noise")) * G0,
                     gyro_rads=float(cfg.value("ekf-gyro-noise")) * DEG,
                     gps_ms=float(cfg.value("ekf-gps-noise")), mag_ut=float(cfg.value("ekf-mag-noise")))
    bias = int(cfg.value("ekf-bias"))
    # without bias states the sensor offsets are unmodelled: Q must cover them. A constant offset sigma_b acts over
    # the correction interval T like a white noise of sigma_b sqrt(T / dt) per sample (same velocity or angle error
    # after T); T = 0.1 s (the GPS rate), the offsets of the noise figures (5 mg, 0.1 deg/s with margin x2)
    dt = 1.0 / float(cfg.value("rate"))
    stretch = math.sqrt(max(1.0, 0.1 / dt))
    if not bias & 2:
        noise.accel_ms2 = math.hypot(noise.accel_ms2, noise.init_accel_bias * stretch)
    if not bias & 1:
        noise.gyro_rads = math.hypot(noise.gyro_rads, noise.init_gyro_bias * stretch)
    field = np.array([cfg.value("mag-field-n"), cfg.value("mag-field-e"), cfg.value("mag-field-d")], dtype=float)
    ekf = classes[code](noise, field, gyro_bias=bool(bias & 1), accel_bias=bool(bias & 2), dtype=dtype)
    from vimu.firmware_sim.filters.ahrs import Ahrs

    backup: ComplementaryFilter | Ahrs = cf
    if int(cfg.value("ekf-backup")) == 1:  # the best no-aiding estimate; cf reproduces the thesis' section 4.1
        ref = (float(field[0]), float(field[1]), float(field[2]))
        backup = Ahrs(ref if any(ref) else None, dtype=dtype)
    return Supervised(ekf, backup, timeout_s=float(cfg.value("ekf-timeout")),
                      roll_var_max_deg2=float(cfg.value("ekf-roll-var-max")),
                      rule=RULES[int(cfg.value("ekf-fallback"))])
