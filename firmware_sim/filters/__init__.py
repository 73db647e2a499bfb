"""Attitude filters, one module each, behind one interface (:class:`firmware_sim.filters.base.Filter`).

Codes are the DBC's FilterType / AngleFilter values.
"""
from __future__ import annotations

from firmware_sim.filters.base import Attitude, Filter, ImuSample

__all__ = ["Attitude", "Filter", "ImuSample", "CODES", "available", "make"]

CODES = {"cf": 0, "ekf-gps": 1, "ekf-mag": 2, "ekf-gps-mag": 3}


def available() -> dict[int, str]:
    """Filter codes this firmware implements."""
    return {0: "cf"}


def make(code: int, **options: float) -> Filter:
    if code == 0:
        from firmware_sim.filters.complementary import ComplementaryFilter

        return ComplementaryFilter(**options)
    raise ValueError(f"filter code {code} is not implemented")
