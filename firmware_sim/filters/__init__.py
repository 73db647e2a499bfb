"""Attitude filters, one module each, behind one interface (:class:`vimu.firmware_sim.filters.base.Filter`).

Codes are the DBC's FilterType / AngleFilter values. An EKF runs supervised, with a backup filter (``ekf-backup``: ahrs,
or the thesis' CF) that the node outputs when the EKF is unhealthy (``ekf-fallback``: the thesis' rule of 4.1, or
by default also while it cannot observe the inclination; :mod:`vimu.firmware_sim.filters.supervisor`).

Every filter computes in one precision, ``make(..., dtype=)``: float64 (the host) or float32 (the MCU's single
precision, :mod:`vimu.firmware_sim.filters.arith`); ``Filter.work()`` says what the last step computed (the MCU cost
model's input, :class:`vimu.firmware_sim.filters.base.Work`).

The filters are one registry (:mod:`vimu.firmware_sim.registry`, ``FILTERS``): a name, its DBC code and a builder
``"module:function"`` taking ``(config, dtype)``, imported on first use. Adding a filter is one module (its class,
and its builder there or in :mod:`~vimu.firmware_sim.filters.build`) plus one line in ``FILTERS`` (and its value in
the DBC's FilterType / AngleFilter tables).
"""
from __future__ import annotations

from typing import Any

import numpy as np

from vimu.firmware_sim.filters.base import Attitude, Filter, ImuSample, Settings, Work
from vimu.firmware_sim.registry import Entry, Registry

__all__ = ["Attitude", "Filter", "ImuSample", "Work", "CODES", "FILTERS", "NAMES", "available", "make"]

FILTERS = Registry("filter", __name__, (
    Entry("cf", "build:cf", 0),
    Entry("ekf-gps", "build:ekf_gps", 1),
    Entry("ekf-mag", "build:ekf_mag", 2),
    Entry("ekf-gps-mag", "build:ekf_gps_mag", 3),
    Entry("ahrs", "build:ahrs", 4),
))
CODES = FILTERS.codes
NAMES = {v: k for k, v in CODES.items()}


def available() -> dict[int, str]:
    """Filter codes this firmware implements."""
    return dict(NAMES)


def make(code: int, config: Settings, dtype: Any = np.float64) -> Filter:
    """The filter ``code`` with its options from ``config`` (``Config()`` for the defaults; the configuration is
    passed in, not imported: the filters sit below the configuration, which checks its codes with :func:`available`).
    ``dtype``: the arithmetic of the filter step, ``np.float64`` (the host) or ``np.float32`` (the MCU's single
    precision: state, covariance, noise and every operation; an EKF's backup too). ValueError for an unknown code."""
    built: Filter = FILTERS.load(int(code))(config, dtype)
    return built
