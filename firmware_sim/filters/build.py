"""Builders of the registered filters: ``(config, dtype) -> Filter``, each filter's options read from the
configuration (:class:`vimu.firmware_sim.filters.base.Settings`). A new filter may keep its builder in its own
module instead; the registry line in :mod:`vimu.firmware_sim.filters` names it.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from vimu.firmware_sim.filters.ahrs import Ahrs
from vimu.firmware_sim.filters.base import Filter, Settings
from vimu.firmware_sim.filters.complementary import ComplementaryFilter
from vimu.firmware_sim.filters.ekf import Ekf, EkfNoise
from vimu.firmware_sim.filters.ekf_gps import EkfGps
from vimu.firmware_sim.filters.ekf_gps_mag import EkfGpsMag
from vimu.firmware_sim.filters.ekf_mag import EkfMag
from vimu.firmware_sim.filters.supervisor import RULES, Supervised
from vimu.firmware_sim.units import DEG, G0


def cf(cfg: Settings, dtype: Any) -> ComplementaryFilter:
    """The thesis' complementary filter (eq. 3.5), weight ``cf-alpha``."""
    return ComplementaryFilter(alpha=float(cfg.value("cf-alpha")), dtype=dtype)


def ahrs(cfg: Settings, dtype: Any) -> Ahrs:
    """The ahrs filter, with the reference field ``mag-field-*`` (none if all zero)."""
    ref = (float(cfg.value("mag-field-n")), float(cfg.value("mag-field-e")), float(cfg.value("mag-field-d")))
    return Ahrs(ref if any(ref) else None, dtype=dtype)


def ekf_gps(cfg: Settings, dtype: Any) -> Filter:
    """:class:`EkfGps`, supervised."""
    return supervised(EkfGps, cfg, dtype)


def ekf_mag(cfg: Settings, dtype: Any) -> Filter:
    """:class:`EkfMag`, supervised."""
    return supervised(EkfMag, cfg, dtype)


def ekf_gps_mag(cfg: Settings, dtype: Any) -> Filter:
    """:class:`EkfGpsMag`, supervised."""
    return supervised(EkfGpsMag, cfg, dtype)


def noise(cfg: Settings) -> EkfNoise:
    """The EKF's noise figures. Without bias states the sensor offsets are unmodelled: Q must cover them. A constant
    offset sigma_b acts over the correction interval T like a white noise of sigma_b sqrt(T / dt) per sample (same
    velocity or angle error after T); T = 0.1 s (the GPS rate), the offsets of the noise figures (5 mg, 0.1 deg/s
    with margin x2)."""
    n = EkfNoise(accel_ms2=float(cfg.value("ekf-accel-noise")) * G0, gyro_rads=float(cfg.value("ekf-gyro-noise")) * DEG,
                 gps_ms=float(cfg.value("ekf-gps-noise")), mag_ut=float(cfg.value("ekf-mag-noise")))
    bias = int(cfg.value("ekf-bias"))
    dt = 1.0 / float(cfg.value("rate"))
    stretch = math.sqrt(max(1.0, 0.1 / dt))
    if not bias & 2:
        n.accel_ms2 = math.hypot(n.accel_ms2, n.init_accel_bias * stretch)
    if not bias & 1:
        n.gyro_rads = math.hypot(n.gyro_rads, n.init_gyro_bias * stretch)
    return n


def supervised(cls: type[Ekf], cfg: Settings, dtype: Any) -> Supervised:
    """The EKF ``cls`` with its backup (``ekf-backup``: 1 ahrs, the best no-aiding estimate; 0 cf, the thesis'
    section 4.1) under the fallback rule ``ekf-fallback``."""
    field = np.array([cfg.value("mag-field-n"), cfg.value("mag-field-e"), cfg.value("mag-field-d")], dtype=float)
    bias = int(cfg.value("ekf-bias"))
    ekf = cls(noise(cfg), field, gyro_bias=bool(bias & 1), accel_bias=bool(bias & 2), dtype=dtype)
    backup: ComplementaryFilter | Ahrs = cf(cfg, dtype)
    if int(cfg.value("ekf-backup")) == 1:
        ref = (float(field[0]), float(field[1]), float(field[2]))
        backup = Ahrs(ref if any(ref) else None, dtype=dtype)
    return Supervised(ekf, backup, timeout_s=float(cfg.value("ekf-timeout")),
                      roll_var_max_deg2=float(cfg.value("ekf-roll-var-max")),
                      rule=RULES[int(cfg.value("ekf-fallback"))])
