"""What passes between the parts of the board, on the floor below them all: the world's :class:`Truth` at an instant
(what a scenario gives and the sensor models read) and one cycle's :class:`Readings` (what the chips deliver to the
read-sensors task, or what a recording holds). Scenarios and sensors both import from here, never each other.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(slots=True)
class Truth:
    """The true motion at time ``t``, the input of the sensor models (eq. 2.2 relates ``omega`` to the Euler
    rates)."""

    t: float
    #: Euler angles ZYX [phi, theta, psi], rad
    euler: np.ndarray
    #: body rates [p, q, r] FRD, rad/s
    omega: np.ndarray
    #: specific force in body FRD, m/s^2 (level at rest: [0, 0, -g0])
    specific_force: np.ndarray
    #: velocity NED, m/s
    velocity: np.ndarray
    #: ambient temperature around the board, degC
    ambient_c: float = 25.0


@dataclass(slots=True)
class Readings:
    """One cycle's readings in physical units, before the firmware's compensation (temperature, zero, hard iron)."""

    accel_g: np.ndarray
    gyro_dps: np.ndarray
    temp_c: float
    mag_ut: np.ndarray | None = None
    gps_vel: np.ndarray | None = None
    saturated: bool = False
    #: accel and gyro as one 6-vector, when the source has it at hand
    imu6: np.ndarray | None = None
    #: the low-pass group delay of the chain that produced the rates (0 when unknown, e.g. a recording)
    delay_s: float = 0.0
    #: wheel speed, m/s, when a reading came this cycle (a recording's speed column)
    speed_ms: float | None = None
    #: the ECU's wheel speeds (front, rear), m/s, when its frame came this cycle (a scenario on wheels)
    wheels_ms: tuple[float, float] | None = None
