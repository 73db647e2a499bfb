"""Physical constants and unit conversions used across the board."""
from __future__ import annotations

import math

G0 = 9.80665  # standard gravity, m/s^2 (the BMI160 'g')
DEG = math.pi / 180.0
RAD = 180.0 / math.pi


def wrap_deg(angle: float) -> float:
    """Wrap an angle in degrees to [-180, 180)."""
    return (angle + 180.0) % 360.0 - 180.0
